site_name: po4ao
site_description: Policy Optimization for Adaptive Optics on your loop or on a simulated extreme-AO bench
docs_dir: docs
strict: true
not_in_nav: |
  results/*.md
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
hooks:
  - tools/docs_reference.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Tutorials:
      - Quick start: tutorials/quickstart.md
      - PO4AO on your own loop: your-loop.md
      - Safe learning: tutorials/safe-learning.md
      - Honest peers (compare): tutorials/peers.md
      - The paper's experiments: tutorials/paper.md
      - Real time: tutorials/realtime.md
      - Behind real-time software (hil): tutorials/rtc.md
      - PO4AO on pyRTC: tutorials/pyrtc.md
  - Concepts:
      - Benches, units and conventions: concepts/benches.md
      - Bad input and crashes: concepts/reliability.md
      - Layout of the code: concepts/layout.md
      - The locked install: concepts/lock.md
  - Reference:
      - Configuration: reference/config.md
      - Command line: reference/cli.md
      - Python API: reference/api.md
  - Results: results.md
