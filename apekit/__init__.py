"""apekit: the Adaptive Prediction Ensemble for out-of-distribution motion forecasting."""

__version__ = "0.1.0"
