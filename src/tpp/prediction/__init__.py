"""Scenario-tree predictors behind one protocol: `make_predictor(name).predict(scene, ego_tree)`."""

from tpp.prediction.base import PREDICTORS, Predictor, make_predictor
from tpp.prediction.kinematic import ConstantVelocityPredictor, KinematicPredictor
from tpp.prediction.reactive import ReactivePredictor

__all__ = [
    "PREDICTORS",
    "ConstantVelocityPredictor",
    "KinematicPredictor",
    "Predictor",
    "ReactivePredictor",
    "make_predictor",
]
