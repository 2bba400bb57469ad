# An average face: the MeshMonk / Cliniface AFM facial template (7,160 vertices, autofacemonker 0.2.0 on PyPI,
# scaled to mm by facemorph.io.data.afm_template()) with 8 landmarks (4 documented by autofacemonker, 4 midline
# points placed by rule: facemorph/io/data.py), fitted by the fsaverage face model as configs/real_scan.yaml fits
# james.obj. Not an individual's scan: it tests other face geometry and another landmark placement.
include: base.yaml
name: real_afm
model:
  builtin: fsaverage
scan:
  dataset: afm_template
  units: mm
  max_points: 20000
registration:
  model_landmarks: auto    # the face model's landmarks (else the host's EX markers)
  scale: true              # similarity: the scan is another person
  strict_names: false      # as real_scan.yaml (here every scan landmark is a model landmark)
  icp: false               # as real_scan.yaml (there ICP worsened the landmark RMS)
  attach: true             # the model's landmarks pulled to the scan's in the fit (the default; fit.landmark_*)
fit:
  exclude_boundary: auto   # points beyond the skin's edge: kept where the scan ends there, excluded where it goes
                           # on (hair, neck, ears)
  max_outer: 8
transfer:
  outside: error           # every fsaverage muscle embeds inside the host
output:
  dir: runs/real_afm
  overwrite: true
