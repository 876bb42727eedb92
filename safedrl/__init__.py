"""safedrl: safe deep reinforcement learning on autonomous systems."""

__version__ = "0.1.0"
