# Grid cell: barrier joint_cbf, perception fixed_camera.
defaults: base.yaml
env:
  perception: fixed_camera
  barrier: joint_cbf
