"""The robot description (one source file) and what is derived from it: kinematics, URDF, MJCF."""

from pathlib import Path

from common.robot.description import ROBOT, Robot

GENERATED_DIR = Path(__file__).resolve().parent / "generated"
URDF_PATH = GENERATED_DIR / "mobigrasp.urdf"
MJCF_PATH = GENERATED_DIR / "mobigrasp.xml"


def generated_files() -> dict[Path, str]:
    """Every generated file and the text it must hold."""
    from common.robot.mjcf import generate_mjcf
    from common.robot.urdf import generate_urdf

    return {URDF_PATH: generate_urdf(ROBOT), MJCF_PATH: generate_mjcf(ROBOT)}


def write_generated() -> list[Path]:
    """Rewrite the generated files (``mobigrasp robot generate``)."""
    GENERATED_DIR.mkdir(exist_ok=True)
    written = []
    for path, text in generated_files().items():
        if not path.exists() or path.read_text() != text:
            path.write_text(text)
        written.append(path)
    return written


__all__ = ["GENERATED_DIR", "MJCF_PATH", "ROBOT", "Robot", "URDF_PATH", "generated_files", "write_generated"]
