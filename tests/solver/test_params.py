"""The parameter models: flat JSON keys, grouped into titled sections in the schema."""
import pytest
from pydantic import ValidationError

from solver.params import REGISTRATION_SECTIONS, RegistrationParams
from solver.sequence.params import SEQUENCE_SECTIONS, SequenceParams


@pytest.mark.parametrize("model, sections", [(RegistrationParams, REGISTRATION_SECTIONS),
                                             (SequenceParams, SEQUENCE_SECTIONS)])
def test_every_field_is_in_one_section_in_declaration_order(model, sections):
    listed = [name for section in sections for name in section.fields]
    assert listed == list(model.model_fields)
    assert len({s.name for s in sections}) == len(sections)


@pytest.mark.parametrize("model, sections", [(RegistrationParams, REGISTRATION_SECTIONS),
                                             (SequenceParams, SEQUENCE_SECTIONS)])
def test_schema_carries_the_sections(model, sections):
    schema = model.model_json_schema()
    assert [s["name"] for s in schema["x-sections"]] == [s.name for s in sections]
    for section in sections:
        for name in section.fields:
            assert schema["properties"][name]["x-section"] == section.name


def test_keys_stay_flat():
    params = RegistrationParams(node_spacing=0.05, robust_kernel="welsch", global_matching=False)
    dumped = params.model_dump()
    assert dumped["node_spacing"] == 0.05 and dumped["robust_kernel"] == "welsch"
    assert RegistrationParams(**dumped) == params
    with pytest.raises(ValidationError):
        RegistrationParams(graph={"node_spacing": 0.05})


@pytest.mark.parametrize("model", [RegistrationParams, SequenceParams])
def test_descriptions_say_what_a_field_does_not_what_was_measured(model):
    for name, field in model.model_fields.items():
        assert field.description, name
        assert "Measured" not in field.description and " -> " not in field.description, name
