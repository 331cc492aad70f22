"""Dataset readers: one module per format, each with plain functions and a dataset class."""
