"""The numpy scenario-tree predictors behind one protocol: `predictor.predict(scene, ego_tree)`.

`PREDICTORS` holds their factories by name; `tpp.registry.make_predictor` resolves every
predictor name (these, the learned models, a checkpoint path).
"""

from tpp.prediction.base import PREDICTORS, Predictor
from tpp.prediction.kinematic import ConstantVelocityPredictor, KinematicPredictor
from tpp.prediction.reactive import ReactivePredictor

__all__ = [
    "PREDICTORS",
    "ConstantVelocityPredictor",
    "KinematicPredictor",
    "Predictor",
    "ReactivePredictor",
]
