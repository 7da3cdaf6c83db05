# Grid cell "state (estimated)": barrier link_cbf, perception state, the actor's ball terms from the
# ball-state estimator (estimator.py) of the head camera's own noisy masked depth, as the robot has
# them; the critic, the rewards, the barriers' training terms, the hits and the launcher keep the
# truth. A fine-tune of the published state Link-CBF cell, which was trained on the true ball:
#   pacman-train --config link_cbf_state_est.yaml --resume policies/link_cbf_state/resume.pt
# (scripts/plans/estimator_and_tracker.txt starts it so with from=). Evaluated on the estimate:
#   pacman-eval --policy runs/.../export   (the ball source it was trained with, from policy.json)
defaults: base.yaml
env:
  perception: state
  barrier: link_cbf
  ball_source: estimator
