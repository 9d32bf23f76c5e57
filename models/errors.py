"""The model package's errors, under the project's one exception tree."""

from __future__ import annotations


class TandemError(Exception):
    """Base of every error tandem raises on purpose."""


class ModelError(TandemError, ValueError):
    """A model, cell or plant was asked for something it cannot be or do."""


class ConfigError(TandemError, ValueError):
    """A configuration value is out of its allowed range (the message names the field)."""
