"""Template rendering: facts -> (system, prompt, target) through the Jinja templates of `prompts/`.

Templates run sandboxed and an undefined variable is an error. Each declares an id, a version and its number of
phrasings in a header comment; the phrasing of a sample is picked from a hash of its id, so the same corpus always
gets the same text and a model does not see one sentence only. Numbers go through the codec's filters.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, fields
from pathlib import Path
from typing import ClassVar

from jinja2 import StrictUndefined, TemplateError, meta, nodes
from jinja2.sandbox import SandboxedEnvironment
from promptdrive.common.errors import PromptDriveError, TimeLimitExceeded, time_limit

from .codec import NumberCodec
from .facts import Facts, ObjectFact, Proposal
from .language import WEATHER_TEXT, object_text, proposal_faults, reason_text

TEMPLATE_NAMES = ("system", "prompt", "target")
# Tasks 2 and 3 (docs/corpus.md): the re-query prompt, the correction prompt and its target. A template folder
# without them builds task 1 only. Task 2's target is task 1's (the consistent action); both share the system text.
TASK_TEMPLATE_NAMES = ("requery", "correction", "correction_target")
TASK_TEMPLATES = {2: ("system", "requery", "target"), 3: ("system", "correction", "correction_target")}
# What a person in the car says, for the instruction episodes (descriptor/instructions.py), and the target's answer
# to it; optional too.
INSTRUCTION_TEMPLATE, ANSWER_TEMPLATE = "instruction", "instruction_answer"
INSTRUCTION_TEMPLATES = (INSTRUCTION_TEMPLATE, ANSWER_TEMPLATE)
MM_TOKENS = "<mm_tokens>"  # where the trainer puts the joint camera + LiDAR tokens
DEFAULT_DIR = Path(__file__).resolve().parents[1] / "prompts"
_HEADER = re.compile(r"\{#-?\s*id:\s*(\w+)\s+version:\s*(\d+)\s+variants:\s*(\d+)\s*-?#\}")

COMMAND_TEXT = {
    "follow_lane": "follow the lane", "left": "turn left at the next junction",
    "right": "turn right at the next junction", "straight": "go straight through the next junction",
    "change_lane_left": "change to the left lane", "change_lane_right": "change to the right lane", "void": "drive on",
}


# Names a template may use whose values are the same for every sample (the environment's globals) besides `variant`:
# a template that uses nothing else renders once per variant.
_CONSTANT_NAMES = frozenset({"variant", "codec", "weather_text", "mm_tokens", "describe_object", "reason"})


# Bounds on one render (a template is user input: --templates).
MAX_RENDER_SECONDS = 2.0  # [s] wall time of one template's render (a frame's templates share their sum)
MAX_OUTPUT_CHARS = 20_000  # characters of one rendered text
MAX_SEQUENCE_LENGTH = 10_000  # items or characters a `*` may make
MAX_EXPONENT = 64  # largest `**` exponent
_DATA = (str, int, float, bool, type(None))  # what a {{ }} may print: data, never an object's repr


class _Bounded(Exception):
    """A render that went past a bound (caught and reported as a TemplateProblem)."""


class _Sandbox(SandboxedEnvironment):
    """The sandbox, with the fields of the facts records read directly: they are plain data, which the sandbox's
    checks (the bulk of the rendering time) would let through anyway. Everything else goes through the checks.
    `**` and `*` are bounded (a huge power or string would hang or eat the memory), and what `{{ }}` prints must be
    data (a function's repr holds a memory address, which would change the text from build to build)."""

    _FIELDS: ClassVar[dict] = {cls: frozenset(f.name for f in fields(cls)) for cls in (Facts, ObjectFact, Proposal)}
    intercepted_binops = frozenset({"**", "*"})

    def call_binop(self, context, operator, left, right):
        if operator == "**" and isinstance(right, (int, float)) and abs(right) > MAX_EXPONENT:
            raise _Bounded(f"'**' with exponent {right} (at most {MAX_EXPONENT})")
        if operator == "*":
            for seq, n in ((left, right), (right, left)):
                if isinstance(seq, (str, list, tuple)) and isinstance(n, int) and len(seq) * n > MAX_SEQUENCE_LENGTH:
                    raise _Bounded(f"'*' making {len(seq) * n} items (at most {MAX_SEQUENCE_LENGTH})")
        return super().call_binop(context, operator, left, right)

    def getattr(self, obj, attribute):
        names = self._FIELDS.get(type(obj))
        if names is not None and attribute in names:
            return obj.__dict__[attribute]
        return super().getattr(obj, attribute)


class TemplateProblem(PromptDriveError):
    """A template that cannot be used; the message names its file."""


@dataclass(frozen=True)
class Template:
    id: str
    version: int
    variants: int
    path: Path
    source: str

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.source.encode()).hexdigest()

    def variant_of(self, sample_id: str) -> int:
        digest = hashlib.sha256(f"{self.id}:{sample_id}".encode()).hexdigest()
        return int(digest[:8], 16) % self.variants


@dataclass
class Rendered:
    system: str
    prompt: str
    target: str
    template_ids: dict[str, str]  # name -> "id@version"
    template_hashes: dict[str, str]  # name -> sha256 of the template source
    variants: dict[str, int]


def load_templates(folder: str | Path | None = None) -> dict[str, Template]:
    """The folder's templates: the task-1 ones (required) and the task-2/3 ones where the folder has them."""
    folder = Path(folder) if folder is not None else DEFAULT_DIR
    out = {}
    for name in TEMPLATE_NAMES + TASK_TEMPLATE_NAMES + INSTRUCTION_TEMPLATES:
        path = folder / f"{name}.j2"
        if not path.is_file() and name not in TEMPLATE_NAMES:
            continue
        if not path.is_file():
            names = ", ".join(n + ".j2" for n in TEMPLATE_NAMES)
            raise TemplateProblem(f"{path}: missing (a template folder holds {names})")
        try:
            source = path.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise TemplateProblem(f"{path}: unreadable ({e})") from None
        m = _HEADER.search(source)
        if not m:
            raise TemplateProblem(f"{path}: no header comment like '{{#- id: {name}  version: 1  variants: 2 -#}}'")
        out[name] = Template(m.group(1), int(m.group(2)), int(m.group(3)), path, source)
    return out


class Renderer:
    def __init__(self, folder: str | Path | None = None, codec: NumberCodec | None = None):
        self.codec = codec or NumberCodec()
        self.templates = load_templates(folder)
        env = _Sandbox(undefined=StrictUndefined, autoescape=False, trim_blocks=True, lstrip_blocks=True,
                       finalize=_data_only)
        c = self.codec
        env.filters.update(speed=c.speed, dist=c.distance, control=lambda v: c.number(v, c.control_decimals))
        env.globals.update(codec=c, weather_text=WEATHER_TEXT, mm_tokens=MM_TOKENS,
                           describe_object=lambda o, lead=False: object_text(o, c, lead),
                           reason=lambda f: reason_text(f, c))
        self._compiled = {}
        self._per_variant: dict[str, dict[int, str]] = {}  # templates that depend on the variant only: their texts
        for name, t in self.templates.items():
            try:
                _refuse_other_files(t, env.parse(t.source))
                self._compiled[name] = env.from_string(t.source)
                if meta.find_undeclared_variables(env.parse(t.source)) <= _CONSTANT_NAMES:
                    self._per_variant[name] = {}
            except TemplateError as e:
                raise TemplateProblem(f"{t.path}: {e}") from e
        self._ids = {n: f"{t.id}@{t.version}" for n, t in self.templates.items()}
        self._hashes = {n: t.sha256 for n, t in self.templates.items()}
        self.folder = Path(folder) if folder is not None else DEFAULT_DIR

    def render(self, facts: Facts) -> Rendered:
        """Task 1: the system text, the prompt and the target of a frame."""
        return self._rendered(facts, TEMPLATE_NAMES)

    def require_tasks(self) -> None:
        """TemplateProblem naming the files when the folder lacks the task-2/3 templates."""
        missing = [f"{n}.j2" for n in TASK_TEMPLATE_NAMES if n not in self.templates]
        if missing:
            raise TemplateProblem(f"{self.folder}: tasks 2 and 3 need {', '.join(missing)} (see the shipped "
                                  f"prompts/)")

    def render_task(self, facts: Facts, task: int, proposal: Proposal, fired: str = "") -> Rendered:
        """Task 2 (re-query: the proposal as the previous answer, with its disagreement) or task 3 (correction: the
        proposal to check; `fired`, the error rule's parts, says what the target corrects, "" to keep it)."""
        faults = proposal_faults(facts, proposal, fired, self.codec) if task == 3 else []
        return self._rendered(facts, TASK_TEMPLATES[task], p=proposal, faults=faults)

    def render_task_context(self, facts, task: int, proposal: Proposal) -> tuple[str, str]:
        """The system text and the task-2/3 prompt only: what a driving LM is given when it is re-queried (task 2)
        or asked to correct a driving model (task 3); `facts` as for render_context."""
        names = TASK_TEMPLATES[task][:2]
        out, _ = self._render(facts, names, p=proposal, faults=[])
        return out[names[0]], out[names[1]]

    def render_instruction(self, instruction, route_seed: int) -> tuple[str, int]:
        """(the words of an instruction episode, which wording said them): the wording from a hash of the route and
        the episode, so a corpus and a benchmark say the same episode the same way."""
        return self._render_episode(INSTRUCTION_TEMPLATE, instruction, route_seed)

    def render_answer(self, instruction, route_seed: int) -> str:
        """The target's answer to an instruction in force: followed, noted, or declined with its reason."""
        return self._render_episode(ANSWER_TEMPLATE, instruction, route_seed)[0]

    def require_instructions(self) -> None:
        """TemplateProblem naming the files when the folder lacks the instruction templates."""
        missing = [f"{n}.j2" for n in INSTRUCTION_TEMPLATES if n not in self.templates]
        if missing:
            raise TemplateProblem(f"{self.folder}: instructions need {', '.join(missing)} (see the shipped "
                                  f"prompts/)")

    def _render_episode(self, name: str, instruction, route_seed: int) -> tuple[str, int]:
        from .instructions import wording_of

        self.require_instructions()
        t = self.templates[name]
        wording = wording_of(instruction, route_seed, t.variants, name)
        try:
            with time_limit(MAX_RENDER_SECONDS, "render"):
                text = self._compiled[name].render(i=instruction, variant=wording).strip()
        except (TemplateError, _Bounded, TimeLimitExceeded, OverflowError, MemoryError, RecursionError) as e:
            raise TemplateProblem(f"{t.path}: {str(e) or type(e).__name__} (instruction {instruction.id})") from None
        return " ".join(text.split()), wording

    def _rendered(self, facts, names: tuple[str, str, str], **extra) -> Rendered:
        out, variants = self._render(facts, names, **extra)
        system, prompt, target = names
        return Rendered(out[system], out[prompt], out[target], {n: self._ids[n] for n in names},
                        {n: self._hashes[n] for n in names}, variants)

    def render_context(self, facts) -> tuple[str, str]:
        """The system text and the prompt only: what a driving LM is given (pd-eval's lm agent). They read what the
        car knows before it acts, so `facts` needs only those fields (speed, the previous control, the target
        point, the command, sample_id) and not the perception a target describes."""
        out, _ = self._render(facts, ("system", "prompt"))
        return out["system"], out["prompt"]

    def _render(self, facts, names: tuple[str, ...], **extra) -> tuple[dict[str, str], dict[str, int]]:
        out, variants = {}, {}
        # One timer for the frame's templates: arming it costs a tenth of a render.
        with time_limit(MAX_RENDER_SECONDS * len(names), "render"):
            for name in names:
                t = self.templates[name]
                variant = variants[name] = t.variant_of(facts.sample_id)
                cache = self._per_variant.get(name)
                if cache is not None and variant in cache:
                    out[name] = cache[variant]
                    continue
                try:
                    out[name] = self._compiled[name].render(f=facts, variant=variant,
                                                            command_text=COMMAND_TEXT[facts.command],
                                                            **extra).strip()
                except (TemplateError, _Bounded, TimeLimitExceeded, OverflowError, MemoryError, RecursionError) as e:
                    what = str(e) or type(e).__name__
                    raise TemplateProblem(f"{t.path}: {what} (sample {facts.sample_id})") from None
                if len(out[name]) > MAX_OUTPUT_CHARS:
                    raise TemplateProblem(f"{t.path}: rendered {len(out[name])} characters (at most "
                                          f"{MAX_OUTPUT_CHARS}) (sample {facts.sample_id})")
                if cache is not None:
                    cache[variant] = out[name]
        return out, variants


def _data_only(value):
    """Jinja's finalize: what `{{ }}` prints must be data."""
    if not isinstance(value, _DATA):
        raise _Bounded(f"printed a {type(value).__name__}, which is not data (a string, number or bool)")
    return value


def _refuse_other_files(t: Template, ast: nodes.Template) -> None:
    """A template renders alone: {% include %}, {% extends %} and {% import %} would read other files."""
    for node_type, tag in ((nodes.Include, "include"), (nodes.Extends, "extends"), (nodes.Import, "import"),
                           (nodes.FromImport, "from ... import")):
        if any(True for _ in ast.find_all(node_type)):
            raise TemplateProblem(f"{t.path}: {{% {tag} %}} is not allowed (a template renders on its own)")
