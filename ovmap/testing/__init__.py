"""Helpers for testing ovmap code (and your own stages): a simulated CUDA device."""

from ovmap.testing.fake_cuda import DeviceMismatch, FakeCuda, FakeCudaTensor, fake_cuda

__all__ = ["DeviceMismatch", "FakeCuda", "FakeCudaTensor", "fake_cuda"]
