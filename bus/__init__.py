"""Transport for car processes on Eclipse Zenoh. Never imports agents/ or formation/."""
