"""Safe multi-agent navigation with MADDPG and a safety layer, as TorchRL modules."""

__version__ = "0.1.0"
