"""Trained movement primitives: `fit` (robust GAMP on the user's demonstrations), the model
that bundles what sampling needs, its one file format, and `refine` (Algorithm 2 with the user's
own system in the loop)."""

from .fit import POLICY_KINDS, FitConfig, fit
from .model import TEST_ENVIRONMENTS, GampModel, load
from .refine import refine
from .serialization import ArtifactError, read_artifact, write_artifact

__all__ = ["POLICY_KINDS", "FitConfig", "fit", "TEST_ENVIRONMENTS", "GampModel", "load", "refine",
           "ArtifactError", "read_artifact", "write_artifact"]
