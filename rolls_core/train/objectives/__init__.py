"""Objectives: what a stage trains and how it is scored. A stage's config names one.

:data:`OBJECTIVES` is the registry ``rolls train`` looks a config's ``objective`` up in:

* ``stage1`` (:mod:`.stage1`): the paper's stage 1;
* ``teacher``, ``stage2``, ``also``, ``uno`` (:mod:`.occupancy`): the LiDAR teacher, stage 2 and
  the ALSO / UnO baselines;
* ``bev_seg``, ``occ_pred`` (:mod:`.downstream`): the downstream heads.

The interface is :class:`.base.Objective`; to add a stage, subclass it (or :class:`Stage1`),
register it here and write its ``params/train_<stage>.yaml``.
"""
from .base import Objective, model_inputs
from .downstream import BevSeg, OccPred
from .occupancy import Also, Stage2, Teacher, Uno
from .stage1 import Stage1

OBJECTIVES: dict[str, type[Objective]] = {
    "stage1": Stage1, "teacher": Teacher, "stage2": Stage2, "also": Also, "uno": Uno,
    "bev_seg": BevSeg, "occ_pred": OccPred,
}

__all__ = ["OBJECTIVES", "Also", "BevSeg", "Objective", "OccPred", "Stage1", "Stage2", "Teacher", "Uno",
           "model_inputs"]
