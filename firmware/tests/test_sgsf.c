#include "test.h"
void suite_sgsf(void) {}
