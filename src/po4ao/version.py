"""The package version, in one place (pyproject.toml reads it; so does every file po4ao writes that records it)."""

__version__ = "0.2.0"
