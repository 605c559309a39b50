# No obstacles: collision checks only where self_collision asks for them.
name: none
