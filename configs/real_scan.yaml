# A real scan: menpo3d's textured face scan james.obj with its 68 landmarks (fetched from PyPI once by
# facemorph.io.data.james()), registered to the face model on its landmarks (similarity),
# then fitted (no ICP: it worsened the landmark fit for this pair). The face model is facemorph.template's fsaverage head with embedded muscles; until that
# module is installed this config stops with exit code 2 and says so, before making a run directory.
# With your own model and scan instead:
#   facemorph fit configs/real_scan.yaml model.builtin=null model.host=host.exf model.muscles=muscles/ \
#       scan.dataset=null scan.path=scan.ply scan.landmarks=scan.csv registration.model_landmarks=model.csv
include: base.yaml
name: real_scan
model:
  builtin: fsaverage
scan:
  dataset: james
  units: mm
  max_points: 20000
registration:
  model_landmarks: auto    # the face model's landmarks (else the host's EX markers)
  scale: true              # similarity: the scan is another person
  strict_names: false      # the scan has more landmarks than the model (68 vs a dozen): use the shared ones
  icp: false               # measured: ICP on the skin worsened the landmark RMS (4.6 -> 5.4 mm) for this pair
  attach: true             # the model's landmarks pulled to the scan's in the fit (the default; fit.landmark_*)
fit:
  exclude_boundary: auto   # points beyond the skin's edge: kept where the scan ends there, excluded where it goes
                           # on (hair, neck, ears)
  max_outer: 8
transfer:
  outside: error           # every fsaverage muscle embeds inside the host
output:
  dir: runs/real_scan      # scripts/demo.sh's run directory, replaced on a rerun
  overwrite: true
