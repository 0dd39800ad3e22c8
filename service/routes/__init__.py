"""The HTTP routes, one module per concern, over the shared :class:`~service.state.ServiceState`."""
