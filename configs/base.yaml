# Shared defaults of the facemorph run configs (included by the others; see facemorph/runconfig.py for every key).
# Paths in a config file resolve against that file; output.dir against the working directory.
fit:
  group: skin              # the host's face group fitted to the scan
  volume_local: 100.0      # k of the pointwise incompressibility term (the default; DESIGN.md §6)
  volume_global: 0.0
  alpha: [0.001, 0.001]    # Sobolev smoothing of the displacement (paper eq. 2), mm²
  beta: [0.001, 0.001, 0.001]
  max_outer: 10            # ICP rounds (each one checkpointed; --resume with more continues a run)
  max_inner: 100           # L-BFGS iterations per round
  tol: 1.0e-4              # stop when the data RMS changes by less than this fraction
  normal_angle: 60.0
  exclude_boundary: true
transfer:
  outside: error           # a muscle point outside the host is an error
  method: full             # all nodal derivatives (DESIGN.md §7)
output:
  figures: true
  formats: [exf, vtu, vtp]
  resolution: 4
device: cpu
dtype: float64
seed: 0
