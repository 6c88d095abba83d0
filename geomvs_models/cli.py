"""Kept until the training tests move to ``geomvs.apps.cli``: the same command."""

from geomvs.apps.cli import main

__all__ = ["main"]
