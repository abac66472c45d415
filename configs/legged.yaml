# GSAT settings for platforms that traverse most of the terrain they see (legged robots; a Husky driven
# through low bushes). Use: gsat train --config configs/legged.yaml ...  (everything else: paper defaults)
#
# - past_window: the cells of the 50 samples (15 s) BEFORE each scan are positives too, not only those of
#   the next 15 s: the robot drove over them as well. Twice the positives, and as many behind the robot as
#   ahead of it, at every range of the crop.
# - dropout 0.3 instead of 0.2 on the head's hidden layers.
# Measured in the README ("Quality on the simulator"): on the legged platform both raise recall against the
# platform truth; on the wheeled one they cost semantic precision, so they are not the defaults.
supervision:
  past_window: 50
model:
  dropout: 0.3
  # the authors' layout without the per-pillar skip: the skip's max over a pillar's points makes one-point
  # pillars (grass at range) look unlike the dense positives, and the legged platform walks through most of them
  cell_skip: none
