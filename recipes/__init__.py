"""Runnable experiments: each module is a script with a typed config and ``--help``."""
