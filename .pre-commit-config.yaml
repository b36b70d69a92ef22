# pre-commit hooks: `.venv/bin/pre-commit install` once, then they run on each commit
# (`.venv/bin/pre-commit run --all-files` runs them on the whole tree).
# The hooks call the tools of the project's venv (pip install -e ".[lint]"), the same versions as CI,
# so pre-commit downloads nothing.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check (the rules of [tool.ruff] in pyproject.toml)
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types_or: [python, pyi]
        require_serial: true
      # mypy, strict on ampc.runtime, ampc.export and ampc.data ([tool.mypy] in pyproject.toml); it checks
      # the configured packages, not the staged files, so it runs once per commit that touches Python.
      - id: mypy
        name: mypy ([tool.mypy] in pyproject.toml)
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
      - id: mkdocs
        name: mkdocs build --strict (when docs, the README, the CLI or the config change)
        entry: .venv/bin/mkdocs build --strict --quiet
        language: system
        files: ^(docs/|mkdocs\.yml|README\.md|CHANGELOG\.md|benchmarks/README\.md|scripts/gen_docs\.py|src/ampc/(cli|config)\.py)
        pass_filenames: false
