"""Every versioned payload capfit reads or writes (job requests and statuses, fit reports, overrides
files, problems), as pydantic models, and the export of their JSON schemas."""
