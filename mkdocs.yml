# The documentation site: `.venv/bin/mkdocs build --strict` (CI, warnings are errors) or
# `.venv/bin/mkdocs serve` to read it locally. Pages live in docs/.
site_name: robustseg
site_description: Measure and improve the adversarial robustness of segmentation models.
docs_dir: docs
theme:
  name: readthedocs
  highlightjs: true
  hljs_languages: [toml, yaml]
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - fenced_code
exclude_docs: |
  *.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Install: install.md
  - Quickstart: quickstart.md
  - Concepts: concepts.md
  - Your own data and models: own-data.md
  - Writing a plugin: plugins.md
  - Library use: library.md
  - Corruptions: corruptions.md
  - Certified segmentation: certify.md
  - Export to ONNX: export.md
  - 'A deployed model, end to end': deployed.md
  - Reliability and security: reliability.md
  - Distributed and workers: distributed.md
  - Reference:
      - CLI: cli.md
      - Bench config: bench.md
  - Results: results.md
  - 'Study: the hidden-distance loss': study-hidden.md
