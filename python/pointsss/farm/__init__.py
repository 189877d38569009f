"""Farm submission: the same shot job for Open Job Description and OpenCue.

    JobSpec                       what to render (stage, frames, tiles, settings, names)
    openjd.write_job(spec, dir)   job template + parameter values (Deadline Cloud, openjd run)
    opencue.write_job(spec, dir)  pyoutline job serialised to the OpenCue XML spec

Every task runs ``python -m pointsss.farm.task ...`` on the farm node, which
needs only the stage, the output folder and pointsss installed: nothing of the
submitting machine.
"""

from .job import JobSpec, compact_frames

__all__ = ["JobSpec", "compact_frames"]
