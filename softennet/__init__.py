"""SoftEnNet ablation harness: depth + lumen multi-task networks for colonoscopy.

Importing the package is light (no torch): the command line and ``softennet.predict`` rely on it.
"""
__version__ = "0.1.0"
