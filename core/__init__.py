"""MPC Lab's engine: robot model, plant, controllers, simulation, metrics and reports
(no web code)."""
