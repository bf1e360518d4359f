"""The papers' maths, one concept per module (torch; no LeRobot policy code):

gateflow       GateFlow's sliced-Wasserstein gate and enhancement (GF-VLA)
swol           SWOL's predictor, loss and stream capture
memory, dit    MVP's episodic memory sequence and DiT diffusion head
so3            rotation conversions and SO(3) sampling
action_layout  which action dims rotate, and rotating an action frame (MVP eq. 5)
perturbation   the non-stationary perturbation signal (GateFlow Table 3)
distributed    data-parallel helpers
"""
