# Morphing the model to another subject (the paper's conclusion: "with adjustment to the volume-preservation
# coefficient, the customization technique can also be used to rapidly morph the face model to another
# subject"): another face has another volume, so the volume weight is relaxed from 100 to 1 and smoothing
# takes its place. The other subject here is menpo3d's dense mean face (template.ply with 68 landmarks, in
# micrometres: scaled to mm on reading), registered by a similarity on its landmarks and ICP. The face model
# is facemorph.template's fsaverage head; until that module is installed this config stops with exit code 2
# and says so, before making a run directory. For a population, run it once per subject scan:
#   facemorph fit configs/morph_subject.yaml scan.dataset=null scan.path=subj01.ply scan.landmarks=subj01.pp
include: base.yaml
name: morph_subject
model:
  builtin: fsaverage
scan:
  dataset: mean_face
  units: auto
  max_points: 20000
registration:
  model_landmarks: auto
  scale: true
  strict_names: false
  icp: true
fit:
  volume_local: 0.02       # relaxed from the default 0.5 (weights are × the length scale², 8 mm here): the
  volume_global: 0.0       # volume may follow the other subject
  cutoff: 10.0
  robust: huber
  max_outer: 15
transfer:
  outside: nearest
