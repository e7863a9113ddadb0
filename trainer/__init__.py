"""The GesVLA trainer: stage 1 (the intent model VLM_int) over data-engine shards.

    from trainer.intent import IntentModel
    model = IntentModel.from_pretrained("runs/s1/checkpoints/last/pretrained_model")
    pred = model.predict(keyframes, gesture, "Pick this up and put it there.")
    pred.text, pred.targets, pred.kv_cache
"""
