"""The paper's cognitive framework (sections 3.1, 3.2, Table 1) over the case library:
feature extraction f(e, x), cognitive control (control.py), scoring, budgets, warm starts,
proposals and importance, curation, and filing results as cases (service.py)."""
