"""po4ao: Policy Optimization for Adaptive Optics (Nousiainen et al. 2022) on a simulated XAO bench."""

__version__ = "0.1.0"
