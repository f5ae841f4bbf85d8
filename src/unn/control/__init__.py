"""Scripted controllers: the model-based catcher oracle."""

from unn.control.oracle import CatcherOracle, oracle_table

__all__ = ["CatcherOracle", "oracle_table"]
