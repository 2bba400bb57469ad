# Shared defaults of the facemorph run configs (included by the others; see facemorph/runs/config/ for every key).
# Paths in a config file resolve against that file; output.dir against the working directory.
fit:
  group: skin              # the host's face group fitted to the scan
  # Weights are dimensionless (fit.smoothing_units: relative): measured against the data term through the
  # model's length scale, so these serve any mesh size and unit (docs/design.md, "Scale-free weights").
  volume_local: 0.5        # k of the pointwise incompressibility term (the default; docs/design.md)
  volume_global: 0.0
  alpha: [0.01, 0.01]      # Sobolev smoothing of the displacement over the skin (paper eq. 2)
  beta: [0.01, 0.01, 0.01]
  max_outer: 10            # ICP rounds at most (each one checkpointed; --resume with more continues a run)
  max_inner: 20            # L-BFGS iterations per round
  tol: 5.0e-3              # stop when the data RMS changed (or would change: predicted) by less than this fraction in a round
  decrease_tol: 1.0e-3     # ... or when the predicted remaining decrease is below this fraction of F
  normal_angle: 60.0
  exclude_boundary: auto   # keep points beyond the skin's edge within a few noise widths (docs/design.md)
transfer:
  outside: error           # a muscle point outside the host is an error
  method: full             # all nodal derivatives (docs/design.md#transfer-mathematics)
output:
  figures: true
  formats: [exf, vtu, vtp]
  resolution: 4
device: cpu
dtype: float64
seed: 0
