# KUKA LBR iiwa 7 R800, the paper's DH Table 1 verbatim (standard DH: Rz(θ) Tz(d) Tx(a) Rx(α)).
# These twists hang the arm below its base at q = 0 (flange at z = -586 mm): it is the real iiwa
# with joint 2 offset by π and joint 3 by -π. Kept as the default because it is what the paper measured.
_target_: ikml.robot.from_dh
name: iiwa7
alpha_deg: [-90, -90, -90, 90, -90, 90, 0]
a_mm: [0, 0, 0, 0, 0, 0, 0]
d_mm: [340, 0, 400, 0, 400, 0, 126]
limits_deg: [[-170, 170], [-120, 120], [-170, 170], [-120, 120], [-170, 170], [-120, 120], [-175, 175]]
