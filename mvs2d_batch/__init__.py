"""``mvs2d-batch``: offline depth for whole sequences on Ray Data, writing what ``mvs2d-client
scan`` writes (the ``batch`` extra; it reads sequences with the client package)."""
