# Grid cell: barrier joint_cbf, perception gimbal.
defaults: base.yaml
env:
  perception: gimbal
  barrier: joint_cbf
