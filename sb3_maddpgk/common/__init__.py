"""What the algorithm stands on: agent groups, the multi-agent vec env, neighbour search, the buffer, networks."""
