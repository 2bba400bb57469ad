# The paper's first validation case (prone gravity loading) on the builtin shell at a finer resolution:
# a broad forward pull with a droop, exactly volume preserving. Table 1 rows come with the truth
# material-point RMS because the deformation is known.
include: base.yaml
name: prone_sag
model:
  builtin: shell
  shape: [10, 8, 2]
scan:
  synthetic:
    case: sag
    points: 8000
    noise: 0.2
    attachments: 60
fit:
  max_outer: 12
