"""DAWN model: encoder, resampler, world predictor, action denoiser, training and evaluation."""

from dawn_data import __version__  # one version for both packages

__all__ = ["__version__"]
