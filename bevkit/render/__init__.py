"""Drawing the world: the privileged BEV, top-down maps and the camera renderer."""
