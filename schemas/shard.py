"""The shard format: MCAP files whose samples are time ranges, on Foxglove well-known schemas.

A sample occupies [start, end] on the shard's clock; every message of the sample lies inside it,
so a sample is read back by a time-range query that MCAP's chunk indexes answer without a scan.
The shard's `gesvla.samples` metadata record maps sample indices to their time ranges.

Topics (all in the "camera" frame):
  /camera/video        foxglove.CompressedVideo  H.264 Annex B, one frame per message; a frame is
                                                 written only when the image changes (pause frames
                                                 repeat the last one), each sample opens on an IDR
  /camera/keyframes    foxglove.CompressedImage  JPEG of the frame at each pause (the image the hand
                                                 holds still over a target), at the keyframe's time
  /camera/depth        foxglove.RawImage         the scene depth, 16UC1 in millimetres (or in the
                                                 depth's own units x 1000 when not metric); v1
                                                 shards: a CompressedImage, 16-bit PNG
  /camera/calibration  foxglove.CameraCalibration
  /hand/landmarks      JSON, one per frame: the 21 landmarks in pixels and in the camera frame
  /annotations         foxglove.ImageAnnotations  landmarks, skeleton and targets, at each video frame
                                                 and keyframe stored
  /sample/label        JSON, one per sample (schemas/sample_label.schema.json)
"""

FORMAT = "gesvla-shard"
VERSION = 2    # 2: depth as RawImage 16UC1 (1: a 16-bit PNG CompressedImage)
READABLE_VERSIONS = ("1", "2")
# How the engine draws a sample from its seed (a manifest's "sampler"; 1 where it has none): a
# dataset is resumed only by the sampler that began it, else one dataset would hold samples of
# two. 2: the hand and the targets' jitter draw from random streams of their own (2026-12-18).
# 3: the middle and ring fingers' proximal phalanges are 10 % shorter (2026-12-18).
# 4: a target is jittered about its box's pixel centre, half a pixel up and left of where it was,
# and no gesture takes the hand or arm into a scene object (2026-12-18).
# 5: a pixel within half a pixel of a box's edge is in the box as the box covers it (pixel edges),
# for the check that a target's pixel names its own candidate; an approach lasts the frame
# intervals drawn for it (it was one frame short), no movement or pause is rounded below its
# lower limit, and the person stands back until the drawn elbow is in front of the eye (2026-12-18).
# 6: the fingertip pauses no farther from the eye than an arm reaches (motion.max_reach), and the
# approach is shortened to fit between that and the elbow's bound (2026-12-18).
SAMPLER = 6
PROFILE = "gesvla"

VIDEO = "/camera/video"
KEYFRAMES = "/camera/keyframes"
DEPTH = "/camera/depth"
CALIBRATION = "/camera/calibration"
LANDMARKS = "/hand/landmarks"
ANNOTATIONS = "/annotations"
LABEL = "/sample/label"

FRAME_ID = "camera"
META_FORMAT = "gesvla.format"     # metadata record: format, version, config hash
META_SAMPLES = "gesvla.samples"   # metadata record: sample index -> "start_ns end_ns"
SAMPLE_GAP_NS = 500_000_000       # clock gap between consecutive samples
FIRST_SAMPLE_NS = 1_000_000_000

DEPTH_UNITS_PER_METRE = 1000.0    # uint16 depth: millimetres
MANIFEST = "manifest.json"
