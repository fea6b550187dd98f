"""fusion_data: everything from flight recordings up to an RGBXYZ dataset on disk.

This layer uses numpy and OpenCV only and never imports torch, so dataset
building runs on machines without it and starts fast.
"""

__version__ = "0.1.0"
