# KUKA LBR iiwa 7 R800 with the standard twists: upright at q = 0 (flange at z = 1266 mm), as KUKA's URDFs.
_target_: ikml.robot.from_dh
name: iiwa7_std
alpha_deg: [-90, 90, 90, -90, -90, 90, 0]
a_mm: [0, 0, 0, 0, 0, 0, 0]
d_mm: [340, 0, 400, 0, 400, 0, 126]
limits_deg: [[-170, 170], [-120, 120], [-170, 170], [-120, 120], [-170, 170], [-120, 120], [-175, 175]]
