"""nerfgrad: sampling-free obstacle gradients and reactive planning in NeRF scenes."""
__version__ = "0.1.0"
