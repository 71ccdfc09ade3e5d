site_name: MR-suspension HIL bench
site_description: A hardware-in-the-loop bench for semi-active (MR damper) full-car suspensions over CAN
docs_dir: docs
site_dir: site
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    scheme: default
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Getting started: index.md
  - The bench on a bus: guide/bench.md
  - The plant and its model: guide/plant.md
  - "The tyre: when the wheel leaves the road": guide/tyre.md
  - Control laws: guide/laws.md
  - "Fidelity: the sine-dwell spikes": guide/fidelity.md
  - "Interoperability: a controller FMU as the law": guide/fmu-law.md
  - Your own ECU: guide/ecu.md
  - "A production-like ECU: CAN FD": guide/canfd.md
  - "A production-like ECU: XCP measurement and calibration": guide/xcp.md
  - "A production-like ECU: UDS diagnostics": guide/diagnostics.md
  - The bus contract: contract.md
  - Test campaigns: guide/campaigns.md
  - Sweeps: guide/sweeps.md
  - The viewer: guide/viewer.md
  - Security: guide/security.md
  - Faults and bad input: guide/faults.md
  - "Interoperability: MDF4": guide/mdf4.md
  - "Interoperability: the plant as an FMU": guide/fmu-plant.md
  - "Fast starts: kernels compiled ahead of time": guide/startup.md
  - "Transports: the host-local bus at its floor, --bus unix, vcan": guide/transport.md
  - "Batches: blocks of lanes, bit for bit the single run": guide/batch.md
  - "Long runs and sweeps: what they cost": guide/long-runs.md
  - Benchmarks: guide/benchmarks.md
  - Reference: guide/reference.md
  - Design: design.md
  - Working on the bench: guide/development.md
  - The paper's comparison (generated):
      - Metrics: report/metrics.md
      - Frequency response: report/frequency_response.md
