"""unilact.eval.provenance.cpu_name: a virtual machine's model name is often generic ("AMD EPYC"),
so the x86 family and model go with it: stage times and bit-identity depend on the generation."""

from unilact.eval.provenance import cpu_name

ZEN1 = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 23\nmodel\t\t: 1\nmodel name\t: AMD EPYC\n\n"
ZEN5 = "processor\t: 0\ncpu family\t: 26\nmodel\t\t: 2\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx512f\n\n"


def test_the_cpu_name_tells_two_generations_apart(tmp_path):
    names = []
    for text in (ZEN1, ZEN5 + ZEN5.replace("processor\t: 0", "processor\t: 1")):  # the first processor's block
        path = tmp_path / "cpuinfo"
        path.write_text(text)
        names.append(cpu_name(path))
    assert names == ["AMD EPYC (family 23, model 1)", "AMD EPYC (family 26, model 2)"]


def test_without_family_the_model_name_alone_and_without_cpuinfo_what_platform_knows(tmp_path):
    path = tmp_path / "cpuinfo"
    path.write_text("processor\t: 0\nmodel name\t: Apple M2\n")
    assert cpu_name(path) == "Apple M2"
    assert cpu_name(tmp_path / "absent")  # platform.processor() or the machine, never empty
