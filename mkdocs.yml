site_name: hwysim
site_description: A vectorised highway traffic simulator and a learned tactical planner (the SwapTransformer pipeline)
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  gen_cli_reference.py
# the ablation's own outputs (hwysim ablation writes them); results/ablation.md includes them
not_in_nav: |
  results/ablation/*.md
  results/ablation-curves/*/*.md

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
  palette:
    - scheme: default
      primary: indigo

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true

plugins:
  - search
  - gen-files:
      scripts:
        - docs/gen_cli_reference.py
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            heading_level: 2
            filters: ["!^_"]

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts:
      - Road and tracks: concepts/road-and-tracks.md
      - Traffic and European rules: concepts/traffic.md
      - Risk for the ego: concepts/risk.md
      - The ego and Travel Assist: concepts/ego-and-travel-assist.md
      - The expert: concepts/expert.md
      - Observations and lane-ID images: concepts/observations.md
      - The dataset: concepts/dataset.md
      - The planner: concepts/planner.md
      - Training: concepts/training.md
      - Evaluation and metrics: concepts/evaluation.md
      - Recordings (Rerun): concepts/recordings.md
      - Gymnasium environment: concepts/gym.md
  - How-to guides:
      - An own track: how-to/own-track.md
      - An own policy in the evaluation: how-to/own-policy.md
      - Reading the dataset (numpy, torch): how-to/read-dataset.md
      - DAgger: how-to/dagger.md
      - Scaling out: how-to/scale-out.md
  - Reference:
      - Command line: reference/cli.md
      - Formats: reference/formats.md
      - Python API:
          - Simulator: reference/api/simulator.md
          - Dataset: reference/api/dataset.md
          - Expert and reference policies: reference/api/expert.md
          - Planner: reference/api/planner.md
          - Evaluation: reference/api/evaluation.md
          - Gymnasium: reference/api/gym.md
          - Recordings: reference/api/viz.md
  - Results:
      - Performance: results/performance.md
      - Performance log: results/performance-log.md
      - Ablation: results/ablation.md
      - Decisions: results/decisions.md
