"""endonav.vessel_builder: arterial centerlines to patient vasculatures."""
