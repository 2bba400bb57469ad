# The main job: the builtin face-like shell (tricubic Hermite host with skin/deep groups) with two embedded
# muscles, fitted with volume preservation to a synthetic gravity-sag scan of it (an exactly
# volume-preserving deformation with 0.2 mm noise), then the muscles carried by host-mesh transfer.
#   facemorph fit configs/demo.yaml                   # -> runs/demo/ (replaced on every run)
#   facemorph fit configs/demo.yaml fit.max_outer=12 --resume
include: base.yaml
name: demo
model:
  builtin: shell
  shape: [8, 6, 1]
scan:
  synthetic:
    case: sag              # forward pull and droop of the soft tissue
    points: 5000
    noise: 0.2             # mm
    attachments: 40        # deep-surface material points held at their true positions (attachment sites)
fit:
  max_outer: 8
output:
  dir: runs/demo
  overwrite: true
