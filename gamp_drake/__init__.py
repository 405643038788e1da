"""gamp_drake: generative adversarial training of products of policies (GAMP), wired into Drake.

Pignat, Girgin, Calinon, "Generative adversarial training of product of policies for robust and
adaptive movement primitives", CoRL 2020. Numpy in, numpy out at the public API; torch inside.

    import gamp_drake as gd
    demos = gd.Demonstrations.from_positions(positions, dt=0.01)   # (n_demos, n_steps, d)
    model = gd.fit(demos, seconds=10, seed=0)
    states, commands = model.sample(20, seed=0)
    model.save("my.gamp"); model = gd.load("my.gamp")
"""

__version__ = "0.1.0"

from .data import Demonstrations, DemonstrationsError, ExecutionRecord, load_lasa, load_letters
from .dynamics import DoubleIntegrator, DynamicsParameters, PerturbedPointMassEnsemble, SimpleIntegrator
from .primitives import (TEST_ENVIRONMENTS, ArtifactError, FitConfig, GampModel, fit, load,
                         refine)
from .training import Algorithm1Config, Algorithm2Config

__all__ = ["Demonstrations", "DemonstrationsError", "ExecutionRecord", "load_lasa", "load_letters",
           "DoubleIntegrator", "DynamicsParameters", "PerturbedPointMassEnsemble", "SimpleIntegrator",
           "TEST_ENVIRONMENTS", "ArtifactError", "FitConfig", "GampModel", "fit", "load", "refine",
           "Algorithm1Config", "Algorithm2Config", "__version__"]
