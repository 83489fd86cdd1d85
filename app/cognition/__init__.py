"""The paper's cognitive framework (sections 3.1, 3.2, Table 1): feature extraction f(e, x),
cognitive control over the case library, cognitive evaluation, and filing results as cases."""
