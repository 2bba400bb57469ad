# A population of subject models from one template (issue #7): the fsaverage face model (facemorph.template)
# morphed to every subject of a manifest with configs/morph_subject.yaml's settings (volume weight relaxed,
# more smoothing, landmark similarity registration), then the population outputs (mean model, per-node
# spread, principal modes) from the subjects that are done. The subjects are real face geometry under known
# deformations (facemorph.population.make_subjects: menpo3d's james and mean face, MNE's fsaverage):
#   facemorph population make runs/population_subjects     # 6 subjects: sNN.ply, sNN.csv, subjects.csv
#   facemorph batch configs/population.yaml                 # -> runs/population/ (rerun: only what changed)
#   facemorph batch configs/population.yaml --dry-run       # what would run, resume or be skipped, and why
#   facemorph batch configs/population.yaml executor=dask scheduler=tcp://HOST:8786 workers=8 run.fit.max_outer=8
# Keys: docs/batch.md. Paths here are relative to this file; output to the working directory.
subjects: ../runs/population_subjects/subjects.csv
run:
  include: morph_subject.yaml     # model, registration and fit settings; each subject brings its own scan
  scan:
    units: mm                     # make_subjects writes millimetres
    max_points: 10000
  registration:
    icp: false                    # measured on these subjects: ICP after the landmark similarity raised the
                                  # landmark RMS (mean-face subjects 6.8 -> 9.7-16.7 mm), as for james
  fit:
    volume_local: 0.5             # the default: morph_subject's relaxed 0.02 inverted elements on two subjects
    max_outer: 8                  # (james, unrelated to fsaverage's head), 10 on one of them when the inner
                                  # solves are cut short; 30 fitted all four either way (data RMS 4.6-5.0 ->
                                  # 1.0-2.1 mm, volume change < 0.01 % in 3 rounds)
  output:
    figures: false                # per-subject figures (pyvista); the population has its own overview
    formats: [exf, vtu]
executor: local                   # local | dask
workers: 2
threads: 1                        # torch threads per worker
scheduler: null                   # dask: tcp://HOST:PORT, or null for a LocalCluster of `workers` processes
output: runs/population
batched: 0
population: true                  # or {modes: 3, figure: false}: facemorph.population.summarize options
