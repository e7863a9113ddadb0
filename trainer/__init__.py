"""The GesVLA trainer: stage 1 (the intent model VLM_int) over data-engine shards.

    from trainer.intent import IntentModel
    model = IntentModel.from_pretrained("runs/s1/checkpoints/last/pretrained_model")
    pred = model.predict(keyframes, gesture, "Pick this up and put it there.")
    pred.text, pred.targets, pred.kv_cache
"""

import os

# OpenMP threads that spin while they wait starve as soon as another process holds a core of a
# small shared CPU: on 2 cores beside one busy process, a training step took 7.7 s with spinning
# threads and 2.6 s with sleeping ones. Only effective before torch is first imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
