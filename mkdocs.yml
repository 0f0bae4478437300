# The documentation site: the guides in docs/ and an API reference built from the docstrings.
#   python3 -m pip install -e ".[docs]"   (also in the "test" extra)
#   mkdocs serve                          # http://127.0.0.1:8000, rebuilt on every edit
#   mkdocs build --strict                 # into site/; tests/test_docs.py runs this
# The getting-started page is notebooks/quickstart.ipynb (docs/quickstart.ipynb is a link to it),
# executed at every build by mkdocs-jupyter: an error in a cell fails the build.
site_name: maxent-jax
site_description: Differentiable Maximum Entropy and Maximum Causal Entropy IRL in JAX
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  _ext/

theme:
  name: material
  font: false          # no Google Fonts: the site builds and renders offline
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: Light mode}

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.details
  - pymdownx.snippets:          # docs/benchmarks.md includes benchmarks/README.md
      base_path: [.]
      check_paths: true

plugins:
  - search
  - autorefs:
      resolve_closest: true
  - mkdocs-jupyter:
      include: ["quickstart.ipynb"]
      execute: true
      allow_errors: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]                  # the package in this checkout, not an installed copy
          options:
            extensions:
              - docs/_ext/sphinx_roles.py   # :func:`x` in docstrings -> a link to x
            docstring_style: google
            docstring_options:
              # the docstrings leave types to the signatures and group parameters ("src, dst:"),
              # which griffe would report as unknown; tests/test_docs.py checks the names instead
              warn_missing_types: false
              warn_unknown_params: false
            docstring_section_style: table
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            merge_init_into_class: true
            members_order: source
            show_if_no_docstring: true    # names in __all__ without a docstring (constants) still appear
            filters: ["!^_"]
            heading_level: 2

nav:
  - Home: index.md
  - Getting started: quickstart.ipynb
  - Guides:
      - Overview: overview.md
      - How to choose: choosing.md
      - Your own MDP and demonstrations: own_mdp.md
      - Custom reward models: reward_models.md
      - Evaluating a learned reward: evaluating.md
      - Performance and scaling: performance.md
      - Conventions (core contract): api.md
      - Researchers' workflow: workflow.md
      - "Hyperparameter gradients, standard errors": hyperparameters.md
      - Several devices: sharding.md
      - Coming from imitation: imitation.md
      - FAQ and troubleshooting: faq.md
  - Results:
      - Route modelling: routing.md
      - "Driving: intersection, objectworld": driving.md
      - "Driving: highway-env, gymnasium": driving_highway.md
      - Benchmarks: benchmarks.md
  - API reference:
      - reference/index.md
      - MDPs and demonstrations: reference/mdp.md
      - Planning: reference/planning.md
      - Visitation: reference/visitation.md
      - Batched runs: reference/batched.md
      - Likelihood and fitting: reference/fit.md
      - Rewards, sampling, metrics: reference/rewards.md
      - Sweeps: reference/sweep.md
      - Sharding: reference/sharding.md
      - Checkpoints: reference/checkpoint.md
      - Plotting: reference/plotting.md
      - Environments: reference/envs.md
      - Routing: reference/routing.md
      - Command line: reference/commands.md
  - About:
      - Citation: citation.md
      - Changelog: changelog.md
