"""MuJoCo FR3 with the eye-in-hand camera, the moving target and the occluders; ground truth."""
