"""The simulated world: towns (road network, lights, stop zones), actors and the world step."""
