"""offirl-bench: a Gymnasium benchmark suite for offline inverse reinforcement learning."""

__version__ = "0.1.0"
