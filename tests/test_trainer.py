"""Stage-1 building blocks as specifications: coordinate bins, tokenizer and grammar, augmentation,
the prefix-LM loss, checkpoints, the geometric baseline and the evaluation's assignment rule.
Everything here runs on constructed inputs in well under a second each."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dataengine.geometry import backproject, project
from schemas import gesture as G
from schemas.answer import AnswerTarget, format_answer, parse_answer
from schemas.tokens import CoordinateBins, Letterbox
from synthetic import table_scene
from trainer.baseline import candidate_centres, pointed_candidate
from trainer.data import collate
from schemas.answer import assign
from trainer.evaluate import score
from trainer.intent import IntentConfig, IntentModel
from trainer.intent.processor_intent import Augment, IntentProcessor, letterbox
from trainer.tokenizer import AnswerGrammar, Tokenizer

TINY = IntentConfig(input_size=(64, 40), d_model=32, n_layers=2, n_heads=2, gesture_hidden=32,
                    cnn_channels=(8, 16, 32), fourier_freqs=4)


def tokenizer(num_bins=256) -> Tokenizer:
    return Tokenizer.build(["Pick this up and put it there.", "Look at these."],
                           ["red block", "blue plate", "green cup"], num_bins)


@pytest.mark.parametrize("num_bins,input_size,image_size", [(256, (192, 112), (1280, 720)),
                                                            (1024, (224, 224), (1280, 720)),
                                                            (100, (64, 40), (640, 480))])
def test_pixels_to_bins_to_pixels_within_half_a_bin(num_bins, input_size, image_size):
    bins = CoordinateBins(num_bins, input_size)
    rng = np.random.default_rng(0)
    uv = rng.uniform(-0.5, np.array(image_size) - 0.5, size=(5000, 2))
    back = bins.to_pixels(bins.to_bins(uv, image_size), image_size)
    half = np.array(bins.half_bin_pixels(image_size))
    assert np.all(np.abs(back - uv) <= half + 1e-9)
    assert bins.to_bins(uv, image_size).min() >= 0 and bins.to_bins(uv, image_size).max() < num_bins


def test_letterbox_keeps_aspect_and_centres_the_image():
    lb = Letterbox.fit((1280, 720), (224, 224))
    corners = lb.to_model(np.array([[-0.5, -0.5], [1279.5, 719.5]]))
    np.testing.assert_allclose(corners, [[-0.5, 48.5], [223.5, 174.5]])   # 126 rows, 49 above and below
    np.testing.assert_allclose(lb.to_image(lb.to_model(np.array([[3.0, 700.0]]))), [[3.0, 700.0]])


def test_answer_tokens_round_trip_to_the_answer_text():
    tok = tokenizer()
    bins = CoordinateBins(256, (192, 112))
    targets = [AnswerTarget("pick", "red block", 612, 334), AnswerTarget("place", "blue plate", 880, 402)]
    xy = Letterbox.fit((1280, 720), bins.input_size).to_model(np.array([[t.u, t.v] for t in targets]))
    ids = tok.encode_answer(targets, bins, xy)
    assert tok.token(ids[0]) == "<bos>" and tok.token(ids[-1]) == "<eos>"
    assert [tok.token(i) for i in ids if tok.is_loc(i)] == [f"<loc{b:04d}>" for b in bins.model_to_bins(xy).flatten()]
    back = tok.decode_answer(ids[1:], bins, (1280, 720))
    assert [(t.verb, t.label) for t in back] == [(t.verb, t.label) for t in targets]
    half = bins.half_bin_pixels((1280, 720))
    for a, b in zip(back, targets):
        assert abs(a.u - b.u) <= half[0] and abs(a.v - b.v) <= half[1]


def test_constrained_decoding_emits_only_well_formed_answers():
    tok = tokenizer()
    bins = CoordinateBins(256, (192, 112))
    torch.manual_seed(0)
    B, max_targets = 64, 3
    g = AnswerGrammar(tok, B, max_targets)
    seqs = []
    for _ in range(40):
        logits = torch.randn(B, tok.size).masked_fill(~g.mask(), float("-inf"))
        nxt = torch.distributions.Categorical(logits=logits).sample()
        g.step(nxt)
        seqs.append(nxt)
    assert bool(g.done.all())
    for seq in torch.stack(seqs, 1).tolist():
        targets = tok.decode_answer(seq, bins, (1280, 720))
        assert 1 <= len(targets) <= max_targets
        assert all(t.label for t in targets)
        assert parse_answer(format_answer(targets)) == [AnswerTarget(t.verb, t.label, round(t.u), round(t.v))
                                                        for t in targets]


def _dot_image(size, points, value=255):
    W, H = size
    img = np.zeros((H, W, 3), np.uint8)
    for x, y in points:
        img[int(round(y)) - 1:int(round(y)) + 2, int(round(x)) - 1:int(round(x)) + 2] = value
    return img


def test_augmentation_moves_targets_and_keypoints_with_the_image():
    """A bright dot drawn at the target and another at the fingertip: after a random zoom and
    shift, the answer's bins and the gesture vector's tip name where the dots went."""
    tok = tokenizer(1024)
    bins = CoordinateBins(1024, (192, 112))
    proc = IntentProcessor(tok, bins, 3, 4)
    image_size = (1280, 720)
    target, tip = np.array([700.0, 420.0]), np.array([560.0, 250.0])
    lb = Letterbox.fit(image_size, bins.input_size)
    img = _dot_image(bins.input_size, lb.to_model(np.stack([target, tip])))
    h = np.zeros((1, G.DIM), np.float32)
    h[0, 9:11] = tip / image_size
    h[0, 11] = 0.8
    aug = Augment(translate=0.1, scale=(0.85, 1.25), brightness=0, contrast=0, saturation=0)
    moved = 0
    for seed in range(5):
        ex = proc.example(img[None], h, "Pick this up.", image_size, [AnswerTarget("pick", "red block", *target)],
                          np.random.default_rng(seed), aug)
        out = ex["images"][0].transpose(1, 2, 0).astype(float).sum(-1)
        locs = [i - tok.loc_base for i in ex["answer"] if tok.is_loc(i)]
        xy = bins.bins_to_model(np.array(locs))
        tip_xy = (ex["gesture"][0, 9:11] + 1) / 2 * np.array(bins.input_size)
        for p in (xy, tip_xy):
            x, y = np.round(p).astype(int)
            # the brightest pixel near the label is the moved dot, within a pixel
            win = out[y - 3:y + 4, x - 3:x + 4]
            dy, dx = np.unravel_index(np.argmax(win), win.shape)
            assert win.max() > 200 and abs(dx - 3) <= 1 and abs(dy - 3) <= 1
        moved += np.abs(xy - lb.to_model(target)).max() > 2
    assert moved >= 4          # the augmentation did move the image, not just leave it


def _batch(model: IntentModel, n_images=(1, 2), seed=0):
    tok, W, H = model.tokenizer, *model.config.input_size
    rng = np.random.default_rng(seed)
    exs = []
    for n in n_images:
        imgs = rng.integers(0, 255, (n, H, W, 3), dtype=np.uint8)
        h = rng.uniform(0.2, 0.8, (n, G.DIM)).astype(np.float32)
        targets = [AnswerTarget("pick", "red block", *rng.uniform(0, 600, 2)) for _ in range(n)]
        exs.append(model.processor.example(imgs, h, "Pick this up and put it there." * (n - 1) or "Look at these.",
                                           (640, 400), targets))
    return exs


def test_loss_is_cross_entropy_on_answer_tokens_only():
    torch.manual_seed(0)
    model = IntentModel(TINY, tokenizer())
    exs = _batch(model, (2, 2))
    batch = collate(exs, model.tokenizer.pad_id)
    out = model(batch)
    logits, loss = out.logits, out.loss
    A = batch["answer"].shape[1]
    assert logits.shape[:2] == (2, A - 1)          # logits exist only where answer tokens are predicted
    tgt, m = batch["answer"][:, 1:], batch["answer_mask"][:, 1:]
    manual = torch.nn.functional.cross_entropy(logits[m], tgt[m])
    torch.testing.assert_close(loss, manual)
    # more padding (prefix or answer) changes nothing
    exs2 = [dict(e) for e in exs]
    exs2.append({**exs[0], "text": np.concatenate([exs[0]["text"]] * 3),
                 "answer": np.concatenate([exs[0]["answer"]] * 2)})
    logits2 = model(collate(exs2, model.tokenizer.pad_id)).logits
    torch.testing.assert_close(logits2[:2, :A - 1], logits, atol=1e-5, rtol=1e-4)


def test_prefix_is_bidirectional_and_answer_causal():
    valid = torch.tensor([[True, True, False, True, True]])
    m = IntentModel.attention_mask(valid, prefix_len=3)[0, 0]
    assert m[0, 1] and m[1, 0] and not m[0, 2]       # prefix sees prefix both ways, never padding
    assert not m[0, 3] and not m[1, 4]               # prefix never sees the answer
    assert m[3, 0] and m[3, 3] and not m[3, 4] and m[4, 3]


def test_saved_model_loads_with_identical_outputs(tmp_path):
    torch.manual_seed(0)
    model = IntentModel(TINY, tokenizer()).eval()
    batch = collate(_batch(model, (2,)), model.tokenizer.pad_id)
    logits = model(batch).logits
    model.save_pretrained(tmp_path / "pretrained_model")
    back = IntentModel.from_pretrained(tmp_path)
    torch.testing.assert_close(back(batch).logits, logits, atol=0, rtol=0)
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 255, (400, 640, 3), dtype=np.uint8) for _ in range(2)]
    h = rng.uniform(0.2, 0.8, (2, G.DIM)).astype(np.float32)
    a, b = model.predict(frames, h, "Pick this up."), back.predict(frames, h, "Pick this up.")
    assert a.text == b.text and parse_answer(a.text)
    assert len(a.kv_cache) == TINY.n_layers
    for (ka, va), (kb, vb) in zip(a.kv_cache, b.kv_cache):
        assert ka.shape[2] > a.prefix_length
        torch.testing.assert_close(ka, kb, atol=0, rtol=0)
        torch.testing.assert_close(va, vb, atol=0, rtol=0)


def test_predict_names_the_type_it_wants_for_intrinsics():
    model = IntentModel(TINY, tokenizer()).eval()
    frames = [np.zeros((400, 640, 3), np.uint8)]
    h = np.full((1, G.DIM), 0.5, np.float32)
    with pytest.raises(TypeError, match="Intrinsics.from_dict"):
        model.predict(frames, h, "Pick this up.", intrinsics={"fx": 900.0, "fy": 900.0, "cx": 320.0, "cy": 200.0})


def test_a_checkpoint_of_another_model_type_is_refused(tmp_path):
    from dataengine.errors import UserError
    (tmp_path / "config.json").write_text('{"model_type": "paligemma", "hidden_size": 8}')
    with pytest.raises(UserError, match="not a gesvla-intent checkpoint"):
        IntentModel.from_pretrained(tmp_path)


def _pointing_vector(scene, target_px, hand_offset_m, K, tip_distance=0.12):
    """A 12-vector of a hand whose index ray passes through the scene point at target_px; the
    hand lies along `hand_offset_m` from the target, its tip `tip_distance` metres away."""
    z = scene.depth[int(target_px[1]), int(target_px[0])]
    p = backproject(*target_px, z, K)
    direction = -np.asarray(hand_offset_m) / np.linalg.norm(hand_offset_m)
    tip = p - tip_distance * direction
    pts = [tip - s * direction for s in (0.14, 0.09, 0.045, 0.0)]      # wrist, MCP, PIP, tip
    px = np.array([project(q, K) for q in pts])
    return np.concatenate([[u / K.width, v / K.height, q[2]] for (u, v), q in zip(px, pts)]).astype(np.float32)


def test_geometric_baseline_picks_the_object_on_the_ray_not_the_one_near_the_fingertip():
    scene = table_scene()
    K = scene.intrinsics
    up = np.array(scene.meta["table_plane"]["normal"])
    boxes = np.array([c.box for c in scene.candidates])
    red_c, blue_c = [(b[:2] + b[2:]) / 2 for b in boxes[:2]]
    # The hand reaches over the red block from its side: its fingertip is nearer to red in the
    # image, but the ray passes above red and meets blue.
    h = _pointing_vector(scene, blue_c, np.array([-1.0, 0, 0]) * 0.25 + 0.2 * up, K, tip_distance=0.25)
    tip_px = h[9:11] * (K.width, K.height)
    assert np.linalg.norm(tip_px - red_c) < np.linalg.norm(tip_px - blue_c)
    centres = candidate_centres(boxes, scene.depth, K)
    assert pointed_candidate(h, centres, K) == 1
    assert pointed_candidate(_pointing_vector(scene, red_c, 0.1 * up + np.array([0.1, 0, 0]), K), centres, K) == 0


def test_a_point_names_the_smallest_box_of_the_verbs_role_or_the_nearest():
    boxes = np.array([[0, 0, 100, 100], [40, 40, 60, 60], [200, 0, 220, 20]])
    roles = ["place", "object", "object"]
    assert assign((50, 50), boxes) == 1                       # smallest containing box
    assert assign((50, 50), boxes, roles, "place") == 0        # a place clause names the plate under the cup
    assert assign((10, 10), boxes, roles, "pick") == 1         # no object box contains it: nearest object
    assert assign((160, 5), boxes) == 2
    # Boxes run along pixel edges: [40, 60) covers pixels 40..59, so u from 39.5 to 59.5.
    assert assign((59.4, 50), boxes) == 1 and assign((59.6, 50), boxes) == 0
    assert assign((39.6, 50), boxes) == 1 and assign((39.4, 50), boxes) == 0
    assert assign((50, 59.4), boxes) == 1 and assign((50, 59.6), boxes) == 0
    assert score([1, 0], [1, 0]) == (True, 1.0)
    assert score([1, 2], [1, 0]) == (False, 0.5)
    assert score([1, 0, 2], [1, 0]) == (False, 1.0)            # an extra target makes the sample wrong


def test_letterbox_of_a_reduced_decode_matches_the_full_image():
    rng = np.random.default_rng(0)
    img = np.kron(rng.integers(0, 255, (9, 16, 3)), np.ones((80, 80, 1))).astype(np.uint8)   # 1280x720 blocks
    full = letterbox(img, (192, 112)).astype(float)
    reduced = letterbox(img[::4, ::4], (192, 112)).astype(float)
    assert np.abs(full - reduced).mean() < 3.0


def test_ray_points_are_the_projections_of_the_index_ray_beyond_the_tip():
    scene = table_scene()
    K = scene.intrinsics
    target = (400.0, 200.0)
    h = _pointing_vector(scene, target, hand_offset_m=(0.1, -0.1, -0.1), K=K)
    proc = IntentProcessor(tokenizer(), CoordinateBins(256, (640, 360)), 3, 4, ray_samples=(0.0, 0.12))
    k = h.reshape(1, 4, 3).astype(np.float64)
    pts = proc.ray_points(k, (K.width, K.height), K)[0]                 # (2, 3): u/W, v/H, depth
    np.testing.assert_allclose(pts[0], k[0, 3], atol=1e-6)             # s = 0 is the tip itself
    # the tip is 0.12 m before the target along the ray (see _pointing_vector)
    np.testing.assert_allclose(pts[1, :2] * (K.width, K.height), target, atol=0.05)
