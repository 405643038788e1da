"""Training: the generator, Algorithm 1 (robust adversarial training), checkpoints."""

from .algorithm1 import Algorithm1Config, RobustTrainer
from .behaviour_cloning import fit_behaviour_cloning
from .checkpoint import load_checkpoint, save_checkpoint
from .generator import TrajectoryGenerator

__all__ = ["Algorithm1Config", "RobustTrainer", "load_checkpoint", "save_checkpoint",
           "TrajectoryGenerator", "fit_behaviour_cloning"]
