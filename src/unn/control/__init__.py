"""Scripted controllers: the model-based catcher oracle, and every task's reference controllers side by side."""

from unn.control.oracle import CatcherOracle
from unn.control.reference import oracle_table

__all__ = ["CatcherOracle", "oracle_table"]
