"""octservo: PCA-based OCT visual servoing to reposition a sample at an earlier biopsy's pose."""

from __future__ import annotations

__version__ = "0.1.0"
