# GSAT settings that navigate best in the simulator's hill benchmark (issue 7; a Husky-class robot, world 1
# and 2 held out). Use: gsat train --config configs/husky-nav.yaml --epochs 8 ...  (everything else: paper
# defaults). Beyond the paper, each off by default:
#
# - split_scale 1.45: the training split calls unlabeled cells normal up to 1.45 r (maps keep d <= r), so the
#   low bushes and hillsides the operator crossed are not pushed out with the rocks;
# - permeability: each pillar's share of the scan's rays that pass through its occupied height band, the
#   input that tells a solid rock from foliage;
# - 4 synthetic rocks (0.2-0.5 m) ray-cast into each training scan, pushed out of the sphere and regressed to
#   0 with weight 0.3.
# Measured in docs/results.md ("Ray permeability as an input; slopes judged by the body"), 8 epochs, best.pt,
# seeds 0-4: world 1 7/4/5/6/4 of 10 with 0.5/1.2/0.9/0.4/1.7 collisions, world 2 9/5/4/5/6 of 10 with
# 0.5/0.1/0.9/0.7/0.4 (the split alone: 4/7/8 of 10 with 2.1/1.4/1.7 on world 1). The target (9/10 with fewer
# collisions than both baselines) is not met; the spread between seeds is large. Navigating with an ensemble of
# three seeds (gsat navigate --checkpoint A/best.pt,B/best.pt,C/best.pt) narrows it: 5-7 of 10 on world 1,
# 5-9 of 10 with 0.1-0.4 collisions on world 2 (docs/results.md, "Ensembles of training seeds").
# Over 20 trials per world the triple of seeds 2-4 gets 14/20 with 0.65 (world 1), 16/20 with 0.35 (world 2) and
# 11/20 with 0.5 (world 3)
# (docs/results.md, "Twenty trials per world").
loss:
  split_scale: 1.45
  synthetic_weight: 0.3
model:
  permeability: true
augment:
  obstacles: 4
