site_name: tsmap
site_description: Dense 3D maps from stereo video
docs_dir: docs
site_dir: site
strict: true
# Page links end in .html, so the built site/ reads straight from disk (file://), no server needed.
use_directory_urls: false
# The generator of the configuration page lives beside it; it is not a page.
exclude_docs: |
  gen_config_reference.py
  __pycache__/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: Light mode}

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    absolute_links: warn
    unrecognized_links: warn
    anchors: warn

nav:
  - Home: index.md
  - Guide:
      - Getting started: getting-started.md
      - Commands: commands.md
      - The run folder: run-folder.md
      - Data formats: data-formats.md
      - Watching a run: viewer.md
      - Accuracy and speed: accuracy-and-speed.md
      - Configuration reference: configuration.md
      - Training TemporalStereo: training.md
  - Design: design.md
  - Experiments:
      - experiments/index.md
      - Stereo visual odometry: experiments/stereo-vo.md
      - KISS-ICP on stereo depth: experiments/kiss-icp-on-stereo.md
      - Map accuracy and fusion: experiments/map-accuracy.md
      - SGBM: experiments/sgbm.md
      - The SGBM pipeline, overlapped: experiments/pipeline-overlap.md
      - Online adaptation: experiments/online-adaptation.md
      - Long drives: experiments/long-drives.md
      - Network and pipeline speed: experiments/network-speed.md
      - The authors' weights: experiments/authors-weights.md
      - Rectifying an own stereo rig: experiments/rectification.md
      - Synthetic worlds that come back: experiments/synthetic-loops.md
      - Loop closure: experiments/loop-closure.md
      - ROS bags and MCAP files: experiments/ros-bags.md
      - EuRoC MAV folders and stereo videos: experiments/own-camera-inputs.md
      - Batches on Ray: experiments/batch.md
      - Resume paths: experiments/resume-paths.md
