"""The application floor: the `station` command line, the bench assembly (real or simulated
devices from the config), the importer and the procedure runner. The only package that imports
procedures, drivers and sim_backend together; nothing imports it."""
