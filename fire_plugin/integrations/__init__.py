"""Host integrations. Each module imports its host (e.g. ``verl``) at the top, so import it
only where that host is installed; nothing else in ``fire_plugin`` imports these modules."""
