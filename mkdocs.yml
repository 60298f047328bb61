site_name: dbstereo-service
site_description: "Real-time stereo depth over HTTP, DBStereo on onnxruntime"
docs_dir: docs
site_dir: runs/site
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
nav:
  - Home: index.md
  - API: api.md
  - Models: models.md
  - Experiment log: experiments.md
  - Deployment: deployment.md
  - Robotics: robotics.md
  - Development: development.md
  - Benchmarks: benchmarks.md
  - Changelog: changelog.md
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
