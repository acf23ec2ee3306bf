site_name: lsw
site_description: Gaussian-splatting RGB-D SLAM (LoopSplat) in NVIDIA Warp
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - Datasets: datasets.md
      - Recordings and live cameras: recordings.md
      - The depth–colour camera model: camera-model.md
      - Accuracy on real sensors: accuracy.md
      - Configuration: configuration.md
      - The pipeline: pipeline.md
      - Evaluation protocol: evaluation.md
      - Batch runs and Ray: batch.md
      - Visualisation: visualisation.md
  - Library API: api.md
  - Benchmarks: benchmarks.md
  - Performance: performance.md
  - Reliability: reliability.md
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            filters: ["!^_"]
            heading_level: 3
validation:
  omitted_files: info
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
