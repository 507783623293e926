"""The 4D-ROLLS network: TPV encoder, per-plane 2D encoder-decoder, height and occupancy heads."""
from .config import ModelConfig
from .losses import masked_height_mse, stage1_losses, weighted_loss
from .net import RollsNet

__all__ = ["ModelConfig", "RollsNet", "masked_height_mse", "stage1_losses", "weighted_loss"]
