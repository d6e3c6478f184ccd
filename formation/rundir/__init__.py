"""The run directory: its layout, its tables and JSON files, exports and ``recording.mcap``.
"""
