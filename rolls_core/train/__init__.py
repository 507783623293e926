"""Training: one loop (:func:`train`), stages as configs (:class:`TrainConfig`, ``objective``)."""
from .config import TrainConfig, load_train_config
from .loop import TrainResult, train
from .objectives import OBJECTIVES, Objective, Stage1

__all__ = ["OBJECTIVES", "Objective", "Stage1", "TrainConfig", "TrainResult", "load_train_config", "train"]
