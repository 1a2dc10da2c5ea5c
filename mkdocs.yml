site_name: jaxparticles
site_description: A differentiable particle engine in JAX
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    - scheme: default

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences

extra_javascript:
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - autorefs
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: false
            members_order: source
            heading_level: 3
            filters: ["!^_"]
            show_bases: false
            merge_init_into_class: true

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - State, forces and energies: guides/forces.md
      - Contact: guides/contact.md
      - Hard constraints: guides/constraints.md
      - Solvers and stiffness: guides/solvers.md
      - Triangle cloth: guides/cloth.md
      - Fitting: guides/fitting.md
      - Data in and out: guides/data.md
      - Speed: guides/speed.md
      - Seeing and touching: guides/seeing.md
  - Experiments:
      - experiments/index.md
      - Convergence order: experiments/convergence.md
      - Energy behaviour: experiments/energy.md
      - Bounce: experiments/bounce.md
      - Throw to a target: experiments/throw.md
      - Long rollouts: experiments/long-rollouts.md
      - Gradient accuracy: experiments/gradient-accuracy.md
      - Identifiability: experiments/identifiability.md
      - Calibration: experiments/calibration.md
      - Posterior: experiments/posterior.md
      - Fitting a stiff cloth: experiments/fit-stiff-cloth.md
      - Constrained dynamics: experiments/constrained-dynamics.md
      - Granular pile: experiments/granular-pile.md
      - Draping a triangle cloth: experiments/drape.md
      - Fitting a triangle cloth's material: experiments/fit-cloth-material.md
      - Interactive frame rate: experiments/interactive-fps.md
  - Benchmarks: benchmarks.md
  - API reference:
      - State and system: api/system.md
      - Forces: api/forces.md
      - Colliders and contact: api/contact.md
      - Simulating: api/simulate.md
      - Fitting: api/fitting.md
      - Neighbour lists: api/neighbors.md
      - Scenes, plots and the window: api/scenes-viz.md
      - Numerics and configuration: api/numerics.md
