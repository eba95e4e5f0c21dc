"""docker/ built and run for real: ``make test-docker`` (marker ``docker``)."""
