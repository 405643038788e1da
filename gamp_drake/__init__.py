"""gamp_drake: generative adversarial training of products of policies (GAMP), wired into Drake.

Pignat, Girgin, Calinon, "Generative adversarial training of product of policies for robust and
adaptive movement primitives", CoRL 2020. Numpy in, numpy out at the public API; torch inside.
"""

__version__ = "0.1.0"
