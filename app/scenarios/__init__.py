"""Scenarios: a request's task and environment turned into a validated ScenarioSpec (presets
merged with patches), stored once by its canonical hash."""
