# The iiwa7 with the standard twists: the same bodies in the same DH frames (see iiwa7.yaml).
extends: iiwa7
