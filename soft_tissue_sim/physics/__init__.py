"""The mass-spring physics: force laws, integrators, contact response, the engine."""
