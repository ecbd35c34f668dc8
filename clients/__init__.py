"""irvs clients: HTTP and Zenoh policy clients, sim and controller adapters."""
