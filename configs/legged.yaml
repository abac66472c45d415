# GSAT settings for platforms that traverse most of the terrain they see (legged robots; a Husky driven
# through low bushes). Use: gsat train --config configs/legged.yaml ...  (everything else: paper defaults)
#
# - past_window: the cells of the 50 samples (15 s) BEFORE each scan are positives too, not only those of
#   the next 15 s: the robot drove over them as well. Twice the positives, and as many behind the robot as
#   ahead of it, at every range of the crop.
# - dropout 0.3 instead of 0.2 on the head's hidden layers.
# - an 18 m x 18 m training grid (120 x 120 cells), the authors' crop for simulated data (+-9 m), instead
#   of 12 m: the 12 m evaluation window and the 8 m maps then lie inside the canvas the network learned on,
#   with their surroundings, and 3.5x as many positives lie beyond 6 m (1.5x beyond 4.5 m). Training costs
#   ~2x per sample.
# Measured in docs/results.md ("Settings for platforms that go almost everywhere"): on the legged platform the window and the dropout raise
# recall against the platform truth, and the grid raises its F1 at every window; on the wheeled one the first
# two cost semantic precision, so they are not the defaults.
grid:
  length_x: 18.0
  length_y: 18.0
supervision:
  past_window: 50
model:
  dropout: 0.3
  # the authors' layout without the per-pillar skip: the skip's max over a pillar's points makes one-point
  # pillars (grass at range) look unlike the dense positives, and the legged platform walks through most of them
  cell_skip: none
