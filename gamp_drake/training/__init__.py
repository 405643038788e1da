"""Training: the generator, Algorithm 1 (robust adversarial training), checkpoints."""

from .algorithm1 import Algorithm1Config, RobustTrainer
from .checkpoint import load_checkpoint, save_checkpoint
from .generator import TrajectoryGenerator

__all__ = ["Algorithm1Config", "RobustTrainer", "load_checkpoint", "save_checkpoint",
           "TrajectoryGenerator"]
