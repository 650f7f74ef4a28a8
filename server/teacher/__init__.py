"""The teacher: labels uploaded images with poses, or refuses them with a reason.

Stages (hloc-style, one module each, each with a ``default_conf``): features -> pairs -> mapping (with
scenemap for the file) -> retrieval -> localize -> gate; teachers.py holds the interface and registry.
"""

from .teachers import Teacher, TeacherError, TeacherResult, build_map, load_teacher

__all__ = ["Teacher", "TeacherError", "TeacherResult", "build_map", "load_teacher"]
