"""The version of svdag, in one place: the package, the client's User-Agent and the CLI read it."""

__version__ = "0.1.0"
