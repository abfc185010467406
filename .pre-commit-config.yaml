# pre-commit (https://pre-commit.com): `pre-commit install` once, then the hooks run on each
# commit; `pre-commit run --all-files` runs them on the whole tree. Ruff's settings are in
# pyproject.toml ([tool.ruff]); keep `rev` equal to the ruff pinned in constraints.txt, so the
# hook and CI (.ci/run) agree.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff-check
        args: [--fix]  # safe fixes only; the commit stops so that you can look at them
      - id: ruff-format

  - repo: https://github.com/pre-commit/pre-commit-hooks
    rev: v6.0.0
    hooks:
      - id: check-added-large-files  # 500 kB: data lives outside the repository

  - repo: local
    hooks:
      # The notebook sources are jupytext percent scripts (notebooks/NN_stage.py): real Python
      # with no outputs, which ruff reads and diffs show. An .ipynb is an executed copy (the
      # registry's and reports/'s), never a source.
      - id: no-ipynb-in-notebooks
        name: notebooks are percent scripts, not .ipynb
        language: fail
        entry: >-
          commit the jupytext percent script notebooks/NN_stage.py instead
          (jupytext --to py:percent NN_stage.ipynb) and leave the .ipynb out:
        files: ^notebooks/.*\.ipynb$
