"""MuJoCo FR3 with the eye-in-hand camera, the moving target and the occluders; ground truth.

model.py (MJCF from Franka's DH table and limits), controller.py (1 kHz camera-twist tracking),
world.py (tags and their motions), watchdog.py (command validation, watchdog), truth.py (projected
corners, exact distances), sim.py (the in-process Simulation), service.py (`sightline robot` over Zenoh),
bench.py (`sightline bench sim`), render.py (optional MuJoCo views).
"""
