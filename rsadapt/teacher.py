"""``rsadapt adapt --teacher``: pseudo labels from a stronger model, the student's own CE stop.

The teacher predicts every target pair (both views; the right view re-aligned by the residual vertical
parallax found under the teacher's prediction), and its left-right consistent pixels become the sparse
pseudo labels and the hole-filled pseudo height fields the student trains on. The student keeps the
consistency early stop on its own predictions. The adapted card records the teacher, and its licence
says that the weights derive from the teacher's pseudo labels: a student of weights whose terms are
not stated may not be redistributed either.

A teacher must be able to label what the student learns: its range has to cover the student's (a
pseudo label cannot leave the teacher's range; the student would learn that the ends of its own range
never occur), and it has to read the target's bands (served by refitting its input convs if need be).
"""
from __future__ import annotations

from dataclasses import dataclass

from .card import ModelCard
from .errors import RsadaptError

PERMISSIVE = ("Apache-2.0", "MIT", "BSD-3-Clause", "BSD-2-Clause", "CC-BY-4.0", "CC0-1.0")


@dataclass
class Teacher:
    tag: str
    card: ModelCard
    model: object


def load_teacher(tag: str, student: ModelCard, *, bands: int, bit_depth: int) -> Teacher:
    """The teacher model for a target of ``bands`` bands and ``bit_depth`` bits, checked against the
    student's card; every refusal is one line naming the teacher and the value."""
    from . import zoo

    try:
        card = ModelCard.load(zoo.resolve(tag) / "card.json")
    except RsadaptError as exc:
        raise RsadaptError(f"adapt --teacher {tag}: {exc}") from None
    (tmin, tmax), (smin, smax) = (tuple(float(v) for v in c.disp_range) for c in (card, student))
    if tmin > smin or tmax < smax:
        raise RsadaptError(f"adapt --teacher {tag}: its range [{tmin:g}, {tmax:g}) does not cover the student "
                           f"{student.name}'s [{smin:g}, {smax:g}): its pseudo labels could not reach the "
                           f"student's range ends (choose a teacher with a wider range)")
    try:
        model = zoo.load_model(tag, pretrained=True, in_chans=bands, bit_depth=bit_depth).eval()
    except RsadaptError as exc:
        raise RsadaptError(f"adapt --teacher {tag}: cannot read the target's {bands} band(s): {exc}") from None
    return Teacher(tag, card, model)


def student_license(teacher: ModelCard, student_license_text: str) -> str:
    """The adapted student's licence line: its own when the teacher's terms are permissive, else a
    restriction that carries the teacher's terms over."""
    if teacher.license in PERMISSIVE:
        return student_license_text
    return (f"derived from pseudo labels of {teacher.name} (licence: {teacher.license}); redistribute only as "
            f"those terms allow")


def teacher_provenance(teacher: ModelCard) -> dict:
    return {"tag": teacher.name, "arch": teacher.arch, "license": teacher.license, "source": teacher.source,
            "sha256": teacher.weights.sha256}
