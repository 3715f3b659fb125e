"""The queue layer: Celery and what is bound to it (the sweeper process)."""
