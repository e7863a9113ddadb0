"""VLM_int, in LeRobot's three files: configuration, modeling, processor."""
from trainer.intent.configuration_intent import IntentConfig
from trainer.intent.modeling_intent import GestureEncoder, IntentModel, IntentPrediction

__all__ = ["IntentConfig", "IntentModel", "IntentPrediction", "GestureEncoder"]
