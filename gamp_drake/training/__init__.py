"""Training: the generator, Algorithm 1 (robust adversarial training) for time-dependent and
(on chunks) time-independent policies, behaviour cloning, checkpoints."""

from .algorithm1 import Algorithm1Config, RobustTrainer
from .algorithm2 import Algorithm2, Algorithm2Config
from .behaviour_cloning import fit_behaviour_cloning
from .chunked import ChunkedAdversarialTrainer, ChunkedConfig, rollout_time_independent
from .checkpoint import load_checkpoint, save_checkpoint
from .time_product import TimeProductConfig, build_time_product_trainer
from .generator import (EnsembleTrajectoryGenerator, PerSampleControllerGenerator, ProductTrajectoryGenerator,
                        TrajectoryGenerator)

__all__ = ["Algorithm1Config", "RobustTrainer", "Algorithm2", "Algorithm2Config", "ChunkedAdversarialTrainer", "ChunkedConfig",
           "rollout_time_independent", "load_checkpoint", "save_checkpoint",
           "TimeProductConfig", "build_time_product_trainer", "TrajectoryGenerator", "PerSampleControllerGenerator", "EnsembleTrajectoryGenerator", "ProductTrajectoryGenerator", "fit_behaviour_cloning"]
