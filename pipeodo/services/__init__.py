"""Services on the core: log I/O (io), the simulator (sim), evaluation (eval), reports (report).

Import the core and each other, never drivers, fusion, mapping or the application."""
