"""Steps that look at the scene behind a description: is its target seen in the frames, does it have points."""
