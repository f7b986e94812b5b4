# The checks CI runs on every change, before each commit: `pip install -e ".[dev]"` then
# `pre-commit install`. Local hooks run the tools the project's environment installed
# (no hook repositories are fetched).
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check --fix
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: ruff format
        language: system
        types: [python]
      - id: mypy
        name: mypy (sim, pipeline)
        entry: mypy
        language: system
        pass_filenames: false
        types: [python]
