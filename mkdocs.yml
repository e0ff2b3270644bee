# The docs site: `mkdocs build --strict` (CI does it; the site/ it writes is not committed).
# The reference pages' tables are generated at build time from the code (docs/hooks.py,
# marl_ems/reference.py); the API pages come from the docstrings (mkdocstrings).
site_name: marl-ems
site_description: >-
  CAVs and signals learning to clear a corridor for an emergency vehicle, in real SUMO
docs_dir: docs
# Links point at .html files, so the built site also reads from disk (file://) without a server.
use_directory_urls: false
exclude_docs: |
  hooks.py
hooks:
  - docs/hooks.py

theme:
  name: material
  font: false  # no Google Fonts: the site builds and reads offline
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

plugins:
  - search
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
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: true  # the config dataclasses, parallel_env
            separate_signature: true
            show_signature_annotations: true
            heading_level: 2

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

# --strict turns every warning into an error: a broken link or anchor, a page missing from the
# nav, a nav entry without its page.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Concepts:
      - The scenario: concepts/scenario.md
      - The start state: concepts/start-state.md
      - Agents and slots: concepts/agents.md
      - The MDP: concepts/mdp.md
      - Controllers: concepts/controllers.md
      - Metrics: concepts/metrics.md
      - Policy bundles: concepts/bundles.md
  - Tutorials:
      - Reproduce the paper: tutorials/reproduce.md
      - Train and evaluate a policy: tutorials/train.md
      - Write a controller: tutorials/controller.md
      - Add a scenario: tutorials/scenario.md
      - A penetration study: tutorials/penetration.md
      - A search with marl-ems tune: tutorials/tune.md
      - Audit a reward before training: tutorials/audit.md
      - On a Ray cluster: tutorials/ray-cluster.md
      - Signal agents and preemption: tutorials/signals.md
      - "The Python API: Gymnasium, evaluate, figures": tutorials/python-api.md
  - Reference:
      - CLI: reference/cli.md
      - Scenario keys: reference/scenario-keys.md
      - Training keys: reference/training-keys.md
      - Result CSV columns: reference/csv-columns.md
      - Python API: reference/api.md
  - Lab notes:
      - About the lab notes: lab-notes/index.md
      - Speed: lab-notes/speed.md
      - Training: lab-notes/training.md
      - Results: lab-notes/results.md
      - Objectives and the audit: lab-notes/objectives.md
      - RLlib and Ray: lab-notes/ray.md
      - Signal agents: lab-notes/signals.md
