# The walking-dodge task: the state Link-CBF cell in worlds that walk on velocity commands when the
# ball comes (env.walking). 60 % of the thrown-at worlds walk on random commands (env.walk's
# ranges, held 3-8 s), tracking them outside the trial windows and dodging inside them, the command
# in the observation throughout; the others stand or walk home as in the paper's recipe, so the
# policy keeps its standing dodge. AMP over the project's clips (sidesteps, steps back, leaps,
# ducks: there is no forward-walking clip yet). Start it from the published cell:
#   pacman-train --config link_cbf_state_walking.yaml --resume policies/link_cbf_state/resume.pt
defaults: base.yaml
env:
  perception: state
  barrier: link_cbf
  walking:
    fraction: 0.6
