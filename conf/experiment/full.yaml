# @package _global_
# The paper's scale: 20 drivers x 100 periods (70 calibration / 30 validation), every model at
# its Table 2 / section 5 settings (60 DDPG episodes, GA 300 x 300 generations x 12 runs).
name: full
profile: full  # this file: the calibration jobs compose experiment=full too
description: "Paper scale: 20 drivers x 100 periods (70/30), 60 DDPG episodes, IDM GA 300 individuals x <=300 generations x 12 runs, adaptivity 30 episodes."
