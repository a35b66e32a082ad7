"""sgpo-diff: Safety Guided Policy Optimization with a differentiable safeguard."""

__version__ = "0.1.0"
