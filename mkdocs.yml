# The API reference: `.venv/bin/pip install -e ".[docs]"`, then
# `.venv/bin/mkdocs build --strict` (what .ci/run does) or `.venv/bin/mkdocs serve`.
# Strict: any warning (a broken reference, a docstring griffe cannot parse) fails the build.
site_name: needle-mj
site_description: A MuJoCo testbed for steering torsionally compliant bevel-tip needles
docs_dir: docs
site_dir: site
strict: true
theme:
  name: readthedocs   # built into mkdocs: no theme package to install
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Guide:
      - The command line: guide/command-line.md
      - Real recordings: guide/real-data.md
      - Integrations and plugins: guide/integrations.md
      - Python API: guide/python-api.md
      - Tissue presets: guide/tissues.md
      - Reliability: guide/reliability.md
  - Examples (tested):
      - Python API: examples/python-api.md
      - Estimators: examples/estimators.md
      - Gymnasium: examples/gymnasium.md
      - Training a policy: examples/rl-training.md
      - ONNX export: examples/onnx.md
  - API reference:
      - "needle_mj: simulator, presets, datasets": api/needle_mj.md
      - "estimation: the estimator interface": api/estimation.md
      - "control: the sliding mode": api/control.md
      - "Experiments: runner, environments, import": api/experiments.md
      - Plugin entry points: api/plugins.md
  - Design notes:
      - Design: design.md
      - "Closed loop: why the paper's EKF misses": closed-loop.md
      - Conventions: conventions.md
      - Literature: literature.md
      - Tooling: tooling.md
markdown_extensions:
  - toc:
      permalink: true
  - admonition
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            # the project's docstrings are prose (units in the names, sources in the text);
            # google style reads the few Args: sections there are
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            members_order: source
            show_signature_annotations: true
            merge_init_into_class: true
            filters: ["!^_"]
