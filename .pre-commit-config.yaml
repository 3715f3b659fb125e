# pre-commit install   (once per clone; the hooks then run on every commit)
# The hooks use the project's own venv (bash scripts/demo.sh or scripts/test.sh creates it), so
# the versions of ruff and mypy are the ones pyproject.toml pins and CI runs.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
