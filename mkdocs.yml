site_name: FiM toolkit
site_description: Foresight in Motion (ICCV 2025) as a toolkit - grid MaxEnt IRL reasoning and trajectory forecasting
docs_dir: docs
site_dir: site
strict: true
theme:
  name: mkdocs
  navigation_depth: 3
  locale: en
exclude_docs: |
  hooks/
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
markdown_extensions:
  - toc:
      permalink: true
  - admonition
  - tables
  - fenced_code
  - pymdownx.superfences
  - pymdownx.highlight:
      use_pygments: true
hooks:
  - docs/hooks/config_reference.py
  - docs/hooks/sphinx_roles.py
plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true
            show_if_no_docstring: false
            docstring_options:
              warn_unknown_params: true
nav:
  - Getting started: index.md
  - Guides:
      - Reading datasets: guides/datasets.md
      - Building datasets: guides/building.md
      - Offline RL datasets (Minari): guides/minari.md
      - Training and resuming: guides/training.md
      - Evaluating and submissions: guides/evaluating.md
      - Predicting and drawing: guides/predicting.md
      - The grid MDP and IRL: guides/grid-mdp.md
      - SB3 agents on learned rewards: guides/sb3.md
      - The multi-agent env: guides/multi-agent.md
      - The closed loop: guides/closed-loop.md
      - Benchmarks: guides/benchmarks.md
      - Documentation: guides/docs.md
  - Design: design.md
  - Configuration reference: reference/configuration.md
  - API reference:
      - reference/api/index.md
      - Scenes and readers: reference/api/fim_env_scenes.md
      - Grid and samples: reference/api/fim_env_grid.md
      - Environments: reference/api/fim_env_envs.md
      - Closed loop: reference/api/fim_env_closed_loop.md
      - IRL engine: reference/api/fim_irl.md
      - Model: reference/api/fim_predictor_model.md
      - Data pipeline: reference/api/fim_predictor_data.md
      - Training: reference/api/fim_predictor_training.md
      - Evaluation and metrics: reference/api/fim_predictor_metrics.md
      - Checkpoints and inference: reference/api/fim_predictor_inference.md
      - Command-line modules: reference/api/fim_predictor_cli.md
