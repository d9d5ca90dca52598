"""Pictures: dataset previews (cameras, bird's-eye view), anchors."""
