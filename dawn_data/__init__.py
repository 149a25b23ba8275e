"""Unified driving dataset: conversion, schema, video I/O, window index and validation.

Conversion, indexing and validation never import torch or training code; commands that need the model
import it lazily, and `dawn_data.window_dataset` (the PyTorch view of the windows) is the one module
built on torch. The model's training reads its windows, targets and clips through this package.
"""

__version__ = "0.1.0"
