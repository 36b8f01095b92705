"""nsr-simulate: closed-loop runs of a certificate's interface, a falsifier, and figures (no torch)."""
