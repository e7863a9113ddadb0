"""Data contracts shared by the data engine, the simulator and the trainer.

Each number that more than one part of the project relies on is defined once here: the scene
layout on disk, camera intrinsics, hand landmark order, the gesture feature layout, the sample
label, shard topics and the shard format version.
"""
