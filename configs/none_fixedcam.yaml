# Grid cell: barrier none, perception fixed_camera.
defaults: base.yaml
env:
  perception: fixed_camera
  barrier: none
