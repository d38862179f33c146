"""Stages: bind config and artifacts to the numerics (load -> compute -> write)."""

from .optimize import optimize
from .pipeline import run_pipeline

__all__ = ["optimize", "run_pipeline"]
