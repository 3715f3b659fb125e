"""capfit's test suite: a package, so helpers import as ``tests.<module>`` in any import mode."""
