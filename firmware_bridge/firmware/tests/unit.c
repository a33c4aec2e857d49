/* The harness behind unit.h. */
#include "unit.h"

int ut_test_failed;
long ut_checks;
static int passed, failed;
static const char *current = "";

void ut_fail(const char *file, int line, const char *what)
{
    fprintf(stderr, "FAIL %s: %s:%d: %s\n", current, file, line, what);
    ut_test_failed = 1;
}

void ut_fail_eq(const char *file, int line, const char *a, const char *b, long long va, long long vb)
{
    fprintf(stderr, "FAIL %s: %s:%d: %s == %s (%lld != %lld)\n", current, file, line, a, b, va, vb);
    ut_test_failed = 1;
}

void ut_run(const char *name, void (*fn)(void))
{
    current = name;
    ut_test_failed = 0;
    fn();
    if (ut_test_failed) {
        failed++;
        printf("not ok %s\n", name);
    } else {
        passed++;
        printf("ok %s\n", name);
    }
}

int ut_summary(void)
{
    printf("firmware tests: %d passed, %d failed (%ld checks)\n", passed, failed, ut_checks);
    return failed == 0 && passed > 0 ? 0 : 1;
}
