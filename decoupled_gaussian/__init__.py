"""DecoupledGaussian: object-scene decoupling for physics-based interaction."""
__version__ = "0.1.0"
