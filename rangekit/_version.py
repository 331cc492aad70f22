"""The rangekit version, in a module of its own so that any part (the shard format too) can name it cheaply."""

__version__ = "0.1.0"
