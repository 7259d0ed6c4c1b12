"""One place gives a domain error its HTTP status (service/errors.py): every code the domain
raises has one there, and no domain error carries a status of its own."""

import re
from pathlib import Path

import jobstore as J
from service import errors as SE
from service.archives import ArchiveError
from service.intake import IntakeError

ROOT = Path(__file__).resolve().parents[2]
RAISED = re.compile(r'\b(IntakeError|ArchiveError|RegistryError|ImageError)\(\s*"([a-z_]+)"')


def test_every_domain_code_has_its_status():
    raised = {}
    for path in sorted((ROOT / "service").rglob("*.py")):
        for kind, code in RAISED.findall(path.read_text()):
            raised.setdefault(code, f"{path.relative_to(ROOT)} ({kind})")
    assert len(raised) > 25, raised
    codes_of_the_store = {J.JobNotFound.code, J.TransitionError.code, J.LayoutBusy.code, J.SettingsError.code}
    missing = sorted(c for c in {*raised, *codes_of_the_store} if c not in SE.STATUS)
    assert not missing, f"codes without a status in service/errors.py: {missing}"


def test_one_code_one_status_across_the_tables():
    tables = (SE.IMAGE_STATUS, SE.REGISTRY_STATUS, SE.ARCHIVE_STATUS, SE.INTAKE_STATUS, SE.JOB_STATUS)
    for code, status in SE.STATUS.items():
        assert {t[code] for t in tables if code in t} == {status}, code


def test_domain_errors_carry_a_code_and_a_field_not_a_status():
    for exc in (IntakeError("too_few_pairs", "3 usable pairs", "pairs"), ArchiveError("archive_unsafe", "a link"),
                J.LayoutBusy("rig2", "abc"), J.SettingsError("bad", "settings"), J.JobNotFound("no job 'x'")):
        assert exc.code in SE.STATUS and not hasattr(exc, "status"), exc
        assert hasattr(exc, "field")
    assert J.LayoutBusy("rig2", "abc").field == "layout" and str(J.JobNotFound("no job 'x'")) == "no job 'x'"
