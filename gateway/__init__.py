"""The product at run time: RSI codec and endpoint, cycle loop, safety, trace, config, CLI."""

__version__ = "0.1.0"
