"""Service-wide foundations: the one settings object and the service's exception tree."""
