"""The web layer: writes rows and files, never trains and never runs the teacher."""
