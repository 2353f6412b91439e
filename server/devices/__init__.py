"""Device ports (typed Protocols) and their adapters: simulators and real drivers."""
