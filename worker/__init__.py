"""capfit: capsule colliders fitted to skinned characters, written into USD."""

__version__ = "0.1.0"
