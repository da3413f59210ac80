"""p2data: calibrated, occlusion-aware 2D-3D training data from RGB-D sequences.

Importing the package has no side effects: no logging set-up, no folders, no downloads.
"""

__version__ = "0.1.0"
