# The documentation site: `mkdocs serve` to read it locally, `mkdocs build --strict` (in CI) to
# check it. Needs requirements-docs.txt (pip install -r requirements-docs.txt).
site_name: safe_pilco
site_description: PILCO and Safe-PILCO in PyTorch — data-efficient, safe model-based reinforcement learning
docs_dir: docs
# build/ is ignored by git (.gitignore)
site_dir: build/site
strict: true
exclude_docs: |
  griffe_examples.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
  - pymdownx.details
  # experiment pages include their TOML file from experiments/ (paths relative to the repository)
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

extra_javascript:
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            extensions:
              - docs/griffe_examples.py:ExampleSections
            docstring_style: google
            docstring_options:
              # the docstrings document several parameters on one line ("low, high: ...")
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Porting from pilco-matlab and TF: porting.md
  - Sampled verification and the monitor: safety-verification.md
  - An unforeseen violation, analysed: unforeseen-violation.md
  - An unforeseen violation, explained: unforeseen-violation.md
  - Command line: cli.md
  - Environments: environments.md
  - Built-in experiments:
      - experiments/index.md
      - mountain-car: experiments/mountain-car.md
      - pendulum-swingup: experiments/pendulum-swingup.md
      - cartpole-swingup: experiments/cartpole-swingup.md
      - cart-double-pendulum: experiments/cart-double-pendulum.md
      - unicycle: experiments/unicycle.md
      - linear-cars: experiments/linear-cars.md
      - linear-cars-unsafe: experiments/linear-cars-unsafe.md
      - obstacle-avoidance: experiments/obstacle-avoidance.md
      - obstacle-avoidance-multi: experiments/obstacle-avoidance-multi.md
      - obstacle-avoidance-mpc: experiments/obstacle-avoidance-mpc.md
      - cartpole-limited: experiments/cartpole-limited.md
      - safe-swimmer: experiments/safe-swimmer.md
  - Performance: performance.md
  - Architecture: architecture.md
  - API reference:
      - api/index.md
      - safe_pilco: api/safe_pilco.md
      - safe_pilco.models: api/models.md
      - safe_pilco.moments: api/moments.md
      - safe_pilco.policy: api/policy.md
      - safe_pilco.safety: api/safety.md
      - safe_pilco.experiment: api/experiment.md
      - safe_pilco.sweep: api/sweep.md
      - safe_pilco.plotting: api/plotting.md
      - safe_pilco.settings: api/settings.md
