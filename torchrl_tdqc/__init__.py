"""torchrl-tdqc: sequential calibration of policies by temporal-difference value learning."""
__version__ = "0.1.0"
