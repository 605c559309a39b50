"""Learned predictors: target position (B, 3) [m] -> joint vector (B, n) [rad].

Heavy dependencies (Lightning, scikit-learn, skops) load only when a model module is imported.
"""

from ikml.models.base import Normalizer, Predictor, TrainData, load_predictor, read_meta

__all__ = ["Normalizer", "Predictor", "TrainData", "load_predictor", "read_meta"]
