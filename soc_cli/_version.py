"""The package's version, in a module of its own: the artifacts' provenance and the CLI read it
without importing the package (which imports the stages).
"""

__version__ = "0.1.0"
