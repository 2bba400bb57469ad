# The paper's second validation case: a puffing cheek (two balls in the buccal cavity), a large local
# forward bulge of 10 mm over one cheek. Surface data alone constrain it less: expect a larger muscle error.
include: base.yaml
name: puffing_cheek
model:
  builtin: shell
  shape: [10, 8, 2]
scan:
  synthetic:
    case: cheek
    points: 8000
    noise: 0.2
    attachments: 60
fit:
  max_outer: 15
