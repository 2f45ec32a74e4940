"""Session recording: Arrow IPC session files that survive kill -9, the SQLite session index and
the data folder. Imports nothing from the runtime, control, fusion, hardware or experiments."""
