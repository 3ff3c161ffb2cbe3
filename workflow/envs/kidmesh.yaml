# Software for every rule when run with `--software-deployment-method conda`.
# The default (`make demo`) runs the rules in the project's .venv instead.
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - torch==2.13.0
      - -e ../..
