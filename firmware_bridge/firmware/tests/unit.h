/* A minimal unit-test harness: CHECK macros, one function per test, a summary line at the end. */
#ifndef UNIT_H
#define UNIT_H

#include <stdio.h>

extern int ut_test_failed;  /* the running test has failed a check */
extern long ut_checks;

void ut_fail(const char *file, int line, const char *what);
void ut_fail_eq(const char *file, int line, const char *a, const char *b, long long va, long long vb);
void ut_run(const char *name, void (*fn)(void));
int ut_summary(void); /* prints "firmware tests: N passed, M failed (K checks)"; returns the exit code */

#define CHECK(cond) do { ut_checks++; if (!(cond)) ut_fail(__FILE__, __LINE__, #cond); } while (0)
#define CHECK_EQ(a, b) do { long long ut_a_ = (long long)(a), ut_b_ = (long long)(b); ut_checks++; \
        if (ut_a_ != ut_b_) ut_fail_eq(__FILE__, __LINE__, #a, #b, ut_a_, ut_b_); } while (0)
#define RUN(fn) ut_run(#fn, fn)

#endif
