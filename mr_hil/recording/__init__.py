"""rerun for both processes: flags, the recorder child, the viewer's scene and blueprint, --serve, screenshots."""
