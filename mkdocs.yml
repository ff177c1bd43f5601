site_name: dalf-retrieval
site_description: Deformable-object retrieval with DALF features
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    primary: teal
nav:
  - Home: index.md
  - User guide: guide.md
  - Python API: api.md
  - CLI reference: reference/cli.md
  - Service and security: service.md
  - Index format: index-format.md
  - How retrieval works: how-it-works.md
  - Benchmark and results: benchmark.md
  - Performance and scale: scale.md
  - Collections of shards: shards.md
  - Identify an object: identify.md
  - Groups of views: groups.md
  - Filtered queries: filters.md
  - Snapshots: snapshots.md
  - The DALF model: model.md
  - Extraction speed: speed.md
  - Training: training.md
  - Design: design.md
  - Development: development.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
