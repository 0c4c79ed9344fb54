site_name: torch_tpgmm
site_description: Task-parameterized Gaussian mixture models, GMR, DMPs and robot kinematics as differentiable PyTorch modules
docs_dir: docs
strict: true
theme:
  name: material
  font: false
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: false
            members_order: source
            merge_init_into_class: true
            show_signature_annotations: false
            separate_signature: true
            filters: ["!^_"]
            show_submodules: false
nav:
  - Home: index.md
  - User guide:
      - How EM is run: em.md
      - Missing frames and dynamics: missing_frames_and_dynamics.md
      - Robots: robots.md
      - Manifolds and control: manifolds_and_control.md
      - Frames beyond the thesis: frames_beyond_the_thesis.md
      - Developing: DEVELOPING.md
  - Reports:
      - Dust sweeping, the main job (4.2): sweeping.md
      - Pizza dough (Fig. 3.6): pizza.md
      - The humanoid's skills: humanoid.md
      - Data02 comparison: data02.md
      - DMPs by GMR (Ch. 5): dmp.md
      - Reaching demo: reaching.md
      - Performance: performance.md
      - "Scale: distributed, streaming, batches of skills, devices, workers": scale.md
  - API reference:
      - core: api/core.md
      - mixtures: api/mixtures.md
      - manifolds: api/manifolds.md
      - control: api/control.md
      - dmp: api/dmp.md
      - dynamics: api/dynamics.md
      - baselines: api/baselines.md
      - robot: api/robot.md
      - sim: api/sim.md
      - tasks: api/tasks.md
      - experiments: api/experiments.md
      - plotting: api/plotting.md
      - datasets: api/datasets.md
